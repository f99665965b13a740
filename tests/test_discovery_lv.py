"""Model-discrepancy discovery on the left ventricle (passive filling: segment strains + cavity volumes).

Default: the fibre rotation against the rule, the segment shares, every candidate column (forward
sensitivities) against finite differences and the adjoint gradient, a negative control and a one-segment
scar (each named effect must be the true one and remove >= 80 % of the misfit).  ``-m slow``: a scar in two segments, a basal spring, a fibre-angle offset, a loaded reference
geometry, atrial tension, and the command on CSV files.  All on a coarse ellipsoid (86 vertices).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cardiac_nlp.cli.main import main
from cardiac_nlp.discovery.loop import discover
from cardiac_nlp.experiments.lv.discovery import (LVDiscovery, LVPassiveModel, loaded_reference_measurements,
                                                  rotate_fibres, segment_shares, synthetic_measurements)
from cardiac_nlp.experiments.lv.model import load_geometry
from cardiac_nlp.geometry.fibres import rule_based_fibres
from cardiac_nlp.runtime.threads import limit_threads

PRESSURES = [0.5, 1.0]


@pytest.fixture(scope="module")
def geom():
    limit_threads(1)
    return load_geometry(None, geometry="human", size=None, resolution=(4, 12, 1))


def test_fibre_rotation_is_the_rule_with_shifted_helix_angles(geom):
    base = rule_based_fibres(geom.mesh, 60.0, -60.0)
    shifted = rule_based_fibres(geom.mesh, 75.0, -45.0)
    rot = rotate_fibres(base, 15.0)
    ok = np.all(np.isfinite(base), axis=(1, 2))
    err = np.abs(np.einsum("vij,vij->vi", rot, shifted))  # |cos| between corresponding rows
    assert np.median(err[ok]) > 1 - 1e-10
    assert np.mean(err[ok] > 1 - 1e-8) > 0.95  # the apex vertex has arbitrary fibres in any rule


def test_segment_shares_are_a_partition_of_unity(geom):
    chi = segment_shares(geom)
    np.testing.assert_allclose(chi.sum(axis=0), 1.0, atol=1e-12)
    assert np.all(chi >= 0)


def test_candidate_columns_match_finite_differences_and_the_adjoint(geom):
    meas = synthetic_measurements(geom, PRESSURES, scar={3: 1.0}, log_spring=0.3)
    lv = LVPassiveModel(geom, meas)
    values = {"a": 1.1, "a_f": 2.4, "scar_3": 0.2, "log_spring": 0.1, "fibre_offset_deg": 2.0, "p0_kPa": 0.1,
              "Ta_kPa": 0.3}
    names = [n for n in values if n != "a_f"]  # a_f enters exactly as a does
    pb, results = lv.solve(values)
    obs0 = lv.observations(pb, results)
    J = lv.jacobian(pb, results, values, names)
    for j, n in enumerate(names):
        h = 1e-5 * max(abs(values[n]), 1.0)
        vp = lv.observations(*lv.solve({**values, n: values[n] + h}))
        vm = lv.observations(*lv.solve({**values, n: values[n] - h}))
        fd = (vp - vm) / (2 * h)
        scale = max(np.max(np.abs(fd)), 1e-12)
        assert np.max(np.abs(J[:, j] - fd)) < 2e-4 * scale, n
    lv.solve(values)
    r = obs0 - lv.data_vector()
    w = np.ones(r.size)
    g_adj = lv.adjoint_gradient(values, names, w)
    np.testing.assert_allclose(g_adj, 2 * J.T @ (w * r), rtol=1e-6, atol=1e-12)


def test_negative_control_noisy_homogeneous_data_names_nothing(geom):
    meas = synthetic_measurements(geom, PRESSURES, noise=0.005, seed=4)
    prob = LVDiscovery(geom, meas)
    res = discover(prob, max_steps=1, confirm=1)
    assert res.added == []
    assert not any(s.significant for s in res.rounds[0].scores)


def test_stiff_scar_in_one_segment_is_named_there(geom):
    meas = synthetic_measurements(geom, PRESSURES, scar={9: 4.0}, noise=0.002, seed=2)
    res = discover(LVDiscovery(geom, meas), max_steps=1, confirm=1)
    assert res.added == ["scar:9"]
    step = res.steps()[0]
    assert step["rank"] == 1
    assert step["relative_drop"] >= 0.8
    assert step["params"]["scar_9"] == pytest.approx(4.0, rel=0.2)


# -- slow hidden-effect cases ---------------------------------------------------------------------------------

def _report(res):
    """Rank of each added effect, its score and the scores of the others (printed with -s)."""
    for r in res.rounds:
        print(f"round {r.index}: " + ", ".join(f"{s.name} {s.reduction:.3g}" for s in r.scores[:6]))
    for s in res.steps():
        print(f"added {s['effect']} (rank {s['rank']}): {s['misfit_before']:.4g} -> {s['misfit_after']:.4g}")


@pytest.mark.slow
def test_stiff_scar_in_two_segments_is_named_by_segment(geom):
    meas = synthetic_measurements(geom, [0.3, 0.6, 1.0], scar={3: 4.0, 4: 4.0}, noise=0.002, seed=1)
    res = discover(LVDiscovery(geom, meas), max_steps=3, confirm=2)
    _report(res)
    assert set(res.added) == {"scar:3", "scar:4"}
    assert 1 - res.final.misfit / res.initial.misfit >= 0.8


@pytest.mark.slow
def test_basal_spring_other_than_the_model_is_named(geom):
    meas = synthetic_measurements(geom, [0.5, 1.0, 1.5], log_spring=math.log(10.0), noise=0.002, seed=1)
    res = discover(LVDiscovery(geom, meas), max_steps=2, confirm=2)
    _report(res)
    assert res.added[0] == "basal-spring" and res.steps()[0]["rank"] == 1
    assert 1 - res.steps()[0]["misfit_after"] / res.initial.misfit >= 0.8
    assert res.final.params["log_spring"] == pytest.approx(math.log(10.0), abs=0.3)


@pytest.mark.slow
def test_fibre_angle_offset_is_named(geom):
    meas = synthetic_measurements(geom, [0.5, 1.0, 1.5], fibre_offset_deg=20.0, noise=0.002, seed=1)
    res = discover(LVDiscovery(geom, meas), max_steps=2, confirm=2)
    _report(res)
    assert res.added[0] == "fibre-angle"
    assert 1 - res.steps()[0]["misfit_after"] / res.initial.misfit >= 0.8
    assert res.final.params["fibre_offset_deg"] == pytest.approx(20.0, abs=3.0)


@pytest.mark.slow
def test_loaded_image_geometry_names_the_loaded_reference(geom):
    """The first-order candidate (load p - p_0 on the image geometry) is ranked first and removes two thirds
    of the misfit (measured: 0.0577 -> 0.0189); the rest is the prestress stiffening that only the exact
    unloading (fixed-point Algorithm 2) reproduces."""
    image, meas = loaded_reference_measurements(geom, 0.5, [0.5, 1.0, 1.5], noise=0.002, seed=1)
    res = discover(LVDiscovery(image, meas), max_steps=1, confirm=2)
    _report(res)
    assert res.added[0] == "loaded-reference" and res.steps()[0]["rank"] == 1
    assert 1 - res.steps()[0]["misfit_after"] / res.initial.misfit >= 0.6


@pytest.mark.slow
def test_residual_atrial_tension_is_named(geom):
    meas = synthetic_measurements(geom, [0.5, 1.0, 1.5], Ta_kPa=3.0, noise=0.002, seed=1)
    res = discover(LVDiscovery(geom, meas), max_steps=2, confirm=2)
    _report(res)
    assert res.added[0] == "atrial-tension"
    assert res.final.params["Ta_kPa"] == pytest.approx(3.0, rel=0.2)


@pytest.mark.slow
def test_discover_lv_command_on_csv_files(tmp_path, capsys, geom):
    meas = synthetic_measurements(load_geometry(None, size="small"), PRESSURES, scar={9: 3.0}, noise=0.002)
    meas.write(tmp_path / "strains.csv", tmp_path / "pv.csv")
    out = tmp_path / "disc"
    code = main(["discover", "--problem", "lv", "--data", f"{tmp_path / 'strains.csv'},{tmp_path / 'pv.csv'}",
                 "--max-steps", "1", "--confirm", "1", "--out", str(out), "--json", "--quiet"])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    assert [s["effect"] for s in d["steps"]] == ["scar:9"]
    assert (out / "report.md").is_file() and (out / "residual_maps.png").is_file()


def test_discover_lv_bad_data_argument_exits_2(tmp_path, capsys):
    code = main(["discover", "--problem", "lv", "--data", "strains.csv", "--out", str(tmp_path / "x")])
    assert code == 2
    assert "strain and the pressure/volume files" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
