"""Simple-shear data loader: formats, conversions, Gauss sampling, eps_rel and one-line input errors."""
from __future__ import annotations

import numpy as np
import pytest

from cardiac_nlp.errors import InputError
from cardiac_nlp.experiments.shear.data import (BUILTIN_DOKOS, MODES, ShearData, load_builtin_dokos,
                                                load_shear_data)


def write(tmp_path, text, name="data.csv"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_builtin_dokos_has_six_sorted_modes_in_mN():
    data = load_builtin_dokos()
    assert data.modes == MODES
    assert data.face_area_mm2 == 9.0
    for curve in data.curves.values():
        assert np.all(np.diff(curve.shear) >= 0)
        assert curve.shear.size >= 13
    # the first fs row of the file: x=0.0398936..., y=0.0744680... kPa -> 9 x that in mN
    fs = data.curves["FS"]
    assert fs.shear[0] == pytest.approx(0.0398936170212766)
    assert fs.force_mN[0] == pytest.approx(9 * 0.0744680851063819)
    assert data.max_shear["FS"] == pytest.approx(0.4886018237082068)
    assert np.allclose(data.stress_kPa("fs"), fs.force_mN / 9.0)
    # the nf rows equal the ns rows in this digitisation
    assert np.array_equal(data.curves["NF"].force_mN, data.curves["NS"].force_mN)
    assert load_shear_data(BUILTIN_DOKOS).source == data.source


def test_formats_agree_and_area_is_a_parameter(tmp_path):
    stress = write(tmp_path, "mode,shear,stress_kPa\nFS,0.2,2.0\nfs,0.1,1.0\nSN,0.1,0.5\nSN,0.3,1.5\n", "s.csv")
    force = write(tmp_path, "mode,shear,force_mN\nFS,0.1,9.0\nFS,0.2,18.0\nSN,0.1,4.5\nSN,0.3,13.5\n", "f.csv")
    dokos = write(tmp_path, "x,y,mode\n0.2,2.0,fs\n0.1,1.0,fs\n0.1,0.5,sn\n0.3,1.5,sn\n", "d.csv")
    loaded = [load_shear_data(p) for p in (stress, force, dokos)]
    for other in loaded[1:]:
        assert other.modes == loaded[0].modes == ("FS", "SN")
        for mode in other.modes:
            assert np.allclose(other.curves[mode].shear, loaded[0].curves[mode].shear)
            assert np.allclose(other.curves[mode].force_mN, loaded[0].curves[mode].force_mN)
    assert loaded[0].curves["FS"].shear.tolist() == [0.1, 0.2]  # sorted
    halved = load_shear_data(stress, face_area_mm2=4.5)
    assert np.allclose(halved.curves["FS"].force_mN, [4.5, 9.0])


def test_interpolation_is_linear_and_anchored_at_origin(tmp_path):
    data = load_shear_data(write(tmp_path, "mode,shear,force_mN\nFS,0.1,1.0\nFS,0.3,5.0\n"))
    assert data.interpolate("FS", 0.2) == pytest.approx(3.0)
    assert data.interpolate("fs", 0.05) == pytest.approx(0.5)  # between (0, 0) and the first datum
    assert np.allclose(data.interpolate("FS", np.array([0.0, 0.1, 0.3])), [0.0, 1.0, 5.0])
    with pytest.raises(InputError, match="outside the data range"):
        data.interpolate("FS", 0.31)
    with pytest.raises(InputError, match="not in the data"):
        data.interpolate("NS", 0.1)


def test_gauss_points_integrate_the_interpolant_exactly():
    data = load_builtin_dokos()
    for mode in data.modes:
        c, w, t = data.gauss_points(mode, 40)
        C = data.max_shear[mode]
        assert c.shape == w.shape == t.shape == (40,)
        assert np.all((c > 0) & (c < C)) and w.sum() == pytest.approx(C)
        assert np.allclose(t, data.interpolate(mode, c))
    # a 1-point rule: the midpoint of [0, C] with weight C
    c, w, _ = data.gauss_points("FS", 1)
    assert c[0] == pytest.approx(data.max_shear["FS"] / 2) and w[0] == pytest.approx(data.max_shear["FS"])
    with pytest.raises(InputError, match="positive integer"):
        data.gauss_points("FS", 0)


def test_midpoint_norm_and_eps_rel_match_the_thesis_claim():
    """Thesis eq. 2.18: 9 Gauss points bring eps_rel below 0.01."""
    data = load_builtin_dokos()
    reference = data.midpoint_norm()
    assert reference > 0
    assert data.relative_gauss_error(9) < 0.01
    assert data.relative_gauss_error(2) > data.relative_gauss_error(9)
    # by hand for one linear mode: t = 10 c on [0, 1], midpoints on the data partition {0, 0.5, 1}
    tiny = ShearData({"FS": ([0.5, 1.0], [5.0, 10.0])})
    assert tiny.midpoint_norm() == pytest.approx(np.sqrt(0.5 * 2.5 ** 2 + 0.5 * 7.5 ** 2))
    assert tiny.gauss_norm(5) == pytest.approx(np.sqrt(100 / 3))  # exact integral of (10 c)^2


def test_to_csv_round_trips_exactly(tmp_path):
    data = load_builtin_dokos()
    out = data.to_csv(tmp_path / "copy.csv")
    assert out.read_text().splitlines()[0] == "mode,shear,force_mN,stress_kPa"
    again = load_shear_data(out)
    for mode in data.modes:
        assert np.array_equal(again.curves[mode].shear, data.curves[mode].shear)
        assert np.array_equal(again.curves[mode].force_mN, data.curves[mode].force_mN)


def test_arrays_are_read_only():
    curve = load_builtin_dokos().curves["FS"]
    with pytest.raises(ValueError):
        curve.force_mN[0] = 0.0


@pytest.mark.parametrize("text, message", [
    ("", "file is empty"),
    ("mode,shear\nFS,0.1\n", "missing column(s) stress_kPa or force_mN"),
    ("FS,0.1,0.2\nFS,0.2,0.4\n", "is data, not a header"),
    ("mode,shear,stress_kPa\nFX,0.1,1\nFX,0.2,2\n", "unknown shear mode 'FX'"),
    ("mode,shear,stress_kPa\nFS,-0.1,1\nFS,0.2,2\n", "negative shear"),
    ("mode,shear,stress_kPa\nFS,0.1,nan\nFS,0.2,2\n", "not a finite number"),
    ("mode,shear,stress_kPa\nFS,0.1,inf\nFS,0.2,2\n", "not a finite number"),
    ("mode,shear,stress_kPa\nFS,0.1,abc\nFS,0.2,2\n", "not a number: 'abc'"),
    ("mode,shear,stress_kPa\nFS,0.1,1\nSN,0.1,1\nSN,0.2,2\n", "mode FS has only 1 point"),
    ("mode,shear,shear,stress_kPa\nFS,0.1,0.1,1\n", "column 'shear' appears twice"),
    ("mode,shear,stress_kPa\nFS,0.1,1\nmode,shear,stress_kPa\nFS,0.2,2\n", "header is repeated"),
    ("mode,shear,stress_kPa,force_mN\nFS,0.1,1,5\nFS,0.2,2,18\n", "ambiguous"),
    ("x,y,mode,stress_kPa\n0.1,1,fs,1\n", "mixes the 'x,y,mode' layout"),
    ("mode,shear,stress_kPa\nFS,0.1\n", "expected 3 cells"),
    ("mode,shear,stress_kPa\n", "no data rows"),
    ("mode,shear,stress_kPa\nFS,,1\nFS,0.2,2\n", "empty cell"),
])
def test_malformed_files_give_one_line_errors_naming_file_and_fix(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(InputError) as info:
        load_shear_data(path)
    text = str(info.value)
    assert message in text
    assert "\n" not in text
    assert str(path) in text
    assert "fix:" in text or "only 1 point" in text or "twice" in text


def test_error_names_line_and_column(tmp_path):
    path = write(tmp_path, "# comment\nmode,shear,stress_kPa\n\nFS,0.1,1\nFS,-0.2,2\n")
    with pytest.raises(InputError, match=r"line 5: field 'shear': negative shear"):
        load_shear_data(path)


def test_missing_folder_and_binary_files(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        load_shear_data(tmp_path / "nope.csv")
    with pytest.raises(InputError, match="is a folder"):
        load_shear_data(tmp_path)
    binary = tmp_path / "b.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81mode")
    with pytest.raises(InputError, match="not a UTF-8 text file"):
        load_shear_data(binary)
