"""LV measurement files: strains and pressure/volume CSVs, round trip and one-line schema errors."""
from __future__ import annotations

import numpy as np
import pytest

from cardiac_nlp.errors import InputError
from cardiac_nlp.experiments.lv.data import LVMeasurements, N_SEGMENTS, load_measurements


def _measurements() -> LVMeasurements:
    rng = np.random.default_rng(0)
    strains = rng.normal(0, 0.05, (3, N_SEGMENTS, 3))
    strains[1, 16, :] = np.nan  # no apex strain at the second time point
    return LVMeasurements([0.0, 0.1, 0.25], [0.93, 2.0, 4.8], [120.0, np.nan, 80.5], strains)


def test_round_trip_keeps_every_value_and_the_missing_ones(tmp_path):
    m = _measurements()
    m.write(tmp_path / "s.csv", tmp_path / "v.csv")
    again = load_measurements(tmp_path / "s.csv", tmp_path / "v.csv")
    assert np.array_equal(again.times, m.times) and np.array_equal(again.pressure_kPa, m.pressure_kPa)
    assert np.array_equal(np.isnan(again.volume_mL), np.isnan(m.volume_mL))
    assert np.array_equal(np.isnan(again.strains), np.isnan(m.strains))
    assert np.allclose(np.nan_to_num(again.strains), np.nan_to_num(m.strains), rtol=0, atol=0)
    assert again.segments_observed() == list(range(1, 18))
    assert again.strain_vector(0, [1, 2], ["c", "l"]).tolist() == [m.strains[0, 0, 0], m.strains[0, 0, 2],
                                                                    m.strains[0, 1, 0], m.strains[0, 1, 2]]


@pytest.mark.parametrize("strains, volumes, message", [
    ("time,segment,strain\n0,1,0.1\n", "time,pressure_kPa,volume_mL\n0,1,100\n", "row 1: missing column"),
    ("time,segment,direction,strain\n0,18,c,0.1\n", "time,pressure_kPa,volume_mL\n0,1,100\n", "row 2: segment 18"),
    ("time,segment,direction,strain\n0,1,x,0.1\n", "time,pressure_kPa,volume_mL\n0,1,100\n", "unknown direction"),
    ("time,segment,direction,strain\n0,1,c,abc\n", "time,pressure_kPa,volume_mL\n0,1,100\n", "row 2: not a number"),
    ("time,segment,direction,strain\n0,1,c,nan\n", "time,pressure_kPa,volume_mL\n0,1,100\n", "is not finite"),
    ("time,segment,direction,strain\n0,1,c,0.1\n0,1,circ,0.2\n", "time,pressure_kPa,volume_mL\n0,1,100\n",
     "row 3: time 0, segment 1, direction c given twice"),
    ("time,segment,direction,strain\n0,1,c,0.1\n", "time,pressure_kPa,volume_mL\n0,-1,100\n", "negative pressure"),
    ("time,segment,direction,strain\n0,1,c,0.1\n", "time,pressure_kPa,volume_mL\n1,1,100\n", "has no row"),
])
def test_schema_errors_name_the_file_row_and_column(tmp_path, strains, volumes, message):
    (tmp_path / "s.csv").write_text(strains)
    (tmp_path / "v.csv").write_text(volumes)
    with pytest.raises(InputError, match=message) as err:
        load_measurements(tmp_path / "s.csv", tmp_path / "v.csv")
    assert "\n" not in str(err.value) and ".csv" in str(err.value)
