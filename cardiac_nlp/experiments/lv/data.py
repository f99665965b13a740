"""Left-ventricle measurements as a user brings them from echo or MRI software (thesis Papers II and III).

Two CSV files, both keyed by the measurement time:

* **strains** -- ``time, segment, direction, strain``: one row per time point, AHA segment (1-17) and
  direction (``c`` circumferential, ``r`` radial, ``l`` longitudinal); strain dimensionless (0.05 = 5 %).
  Not every segment or direction needs to be present; missing ones are NaN in the table.
* **pressure / volume** -- ``time, pressure_kPa, volume_mL``: one row per time point; ``volume_mL`` may be
  empty where no volume was measured.

An optional third file, **scar fractions** -- ``segment, scar_fraction``: the fraction (0-1) of each AHA
segment's volume that is scar (late-gadolinium-enhancement MRI, thesis Fig. 4.2); :func:`read_scar_fractions`.

``time`` is any increasing number (seconds, or the index of the measurement point); the strain file's times
must all appear in the pressure file.  :class:`LVMeasurements` joins both into arrays over the time points.
Every schema error is one line naming the file, the row (1-based, header = row 1) and the column, with the fix.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ...errors import InputError
from ...runtime.checkpoint import atomic_write_text

DIRECTIONS = ("c", "r", "l")
DIRECTION_ALIASES = {"c": "c", "circ": "c", "circumferential": "c", "r": "r", "rad": "r", "radial": "r",
                     "l": "l", "long": "l", "longitudinal": "l"}
N_SEGMENTS = 17
STRAIN_COLUMNS = ("time", "segment", "direction", "strain")
VOLUME_COLUMNS = ("time", "pressure_kPa", "volume_mL")
SCAR_COLUMNS = ("segment", "scar_fraction")


@dataclass
class LVMeasurements:
    """Measurements at ``times`` (n_t,): ``pressure_kPa`` (n_t,), ``volume_mL`` (n_t,, NaN where not measured),
    ``strains`` (n_t, 17, 3) over AHA segments 1..17 and directions (c, r, l), NaN where not measured."""

    times: np.ndarray
    pressure_kPa: np.ndarray
    volume_mL: np.ndarray
    strains: np.ndarray
    source: str = "<memory>"

    def __post_init__(self):
        self.times = np.asarray(self.times, float)
        self.pressure_kPa = np.asarray(self.pressure_kPa, float)
        self.volume_mL = np.asarray(self.volume_mL, float)
        self.strains = np.asarray(self.strains, float)
        n = self.times.size
        if self.pressure_kPa.shape != (n,) or self.volume_mL.shape != (n,) or self.strains.shape != (n, N_SEGMENTS, 3):
            raise InputError("measurement arrays do not match the time points", source=self.source)

    @property
    def n_times(self) -> int:
        return int(self.times.size)

    def segments_observed(self) -> list[int]:
        """AHA segments (1-based) with at least one strain value."""
        return [s + 1 for s in range(N_SEGMENTS) if np.any(np.isfinite(self.strains[:, s, :]))]

    def strain_vector(self, k: int, segments: Sequence[int], directions: Sequence[str] = DIRECTIONS) -> np.ndarray:
        """Strains of time point ``k`` segment-major over ``segments`` x ``directions`` (the order of
        :class:`~cardiac_nlp.mechanics.observations.RegionalStrain`)."""
        cols = [DIRECTIONS.index(d) for d in directions]
        return self.strains[k][np.asarray(segments, int) - 1][:, cols].reshape(-1)

    def select(self, indices: Sequence[int]) -> "LVMeasurements":
        idx = np.asarray(indices, int)
        return LVMeasurements(self.times[idx], self.pressure_kPa[idx], self.volume_mL[idx], self.strains[idx],
                              self.source)

    # -- files ----------------------------------------------------------------------------------------------
    def write(self, strains_path, volumes_path) -> None:
        """Write both CSV files (atomically; floats round-trip exactly)."""
        rows = ["time,segment,direction,strain"]
        for k, t in enumerate(self.times):
            for s in range(N_SEGMENTS):
                for j, d in enumerate(DIRECTIONS):
                    v = self.strains[k, s, j]
                    if np.isfinite(v):
                        rows.append(f"{float(t)!r},{s + 1},{d},{float(v)!r}")
        atomic_write_text(strains_path, "\n".join(rows) + "\n")
        rows = ["time,pressure_kPa,volume_mL"]
        for t, p, v in zip(self.times, self.pressure_kPa, self.volume_mL):
            rows.append(f"{float(t)!r},{float(p)!r}," + ("" if not np.isfinite(v) else repr(float(v))))
        atomic_write_text(volumes_path, "\n".join(rows) + "\n")


def _read_rows(path, columns: Sequence[str]) -> tuple[str, list[tuple[int, dict]]]:
    name = str(path)
    p = Path(path)
    if not p.exists():
        raise InputError("file not found", source=name, fix="check the path")
    if p.is_dir():
        raise InputError("is a folder, not a CSV file", source=name, fix="pass the CSV file inside it")
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"not a UTF-8 text file (byte {exc.start})", source=name, fix="save it as UTF-8 CSV") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        raise InputError("empty file", source=name, fix=f"the header must be '{','.join(columns)}'") from None
    header = [h.strip() for h in header]
    missing = [c for c in columns if c not in header]
    if missing:
        raise InputError(f"row 1: missing column(s) {', '.join(missing)}", source=name, field="header",
                         fix=f"the header must be '{','.join(columns)}'")
    dup = [c for c in columns if header.count(c) > 1]
    if dup:
        raise InputError(f"row 1: column '{dup[0]}' appears twice", source=name, field=dup[0])
    index = {c: header.index(c) for c in columns}
    rows = []
    for r, raw in enumerate(reader, start=2):
        if not raw or all(not c.strip() for c in raw):
            continue
        if len(raw) < len(header):
            raw = raw + [""] * (len(header) - len(raw))
        rows.append((r, {c: raw[i].strip() for c, i in index.items()}))
    if not rows:
        raise InputError("no data rows", source=name, fix="add at least one row below the header")
    return name, rows


def _number(name: str, row: int, column: str, text: str, *, allow_empty: bool = False) -> float:
    if text == "" and allow_empty:
        return math.nan
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"row {row}: not a number: {text!r}", source=name, field=column,
                         fix="write a decimal number, e.g. 0.05") from None
    if not math.isfinite(v):
        raise InputError(f"row {row}: {text!r} is not finite", source=name, field=column,
                         fix="leave the value out instead of writing NaN/inf")
    return v


def _segment(name: str, row: int, text: str) -> int:
    try:
        seg = int(float(text))
        if float(text) != seg:
            raise ValueError
    except ValueError:
        raise InputError(f"row {row}: segment {text!r} is not an integer", source=name, field="segment",
                         fix="use AHA segment numbers 1-17") from None
    if not 1 <= seg <= N_SEGMENTS:
        raise InputError(f"row {row}: segment {seg} outside 1-17", source=name, field="segment",
                         fix="use AHA segment numbers 1-17")
    return seg


def read_strains(path) -> tuple[np.ndarray, np.ndarray]:
    """(times (n_t,), strains (n_t, 17, 3)) from a ``time,segment,direction,strain`` CSV."""
    name, rows = _read_rows(path, STRAIN_COLUMNS)
    parsed = []
    for r, row in rows:
        t = _number(name, r, "time", row["time"])
        seg = _segment(name, r, row["segment"])
        d = DIRECTION_ALIASES.get(row["direction"].lower())
        if d is None:
            raise InputError(f"row {r}: unknown direction {row['direction']!r}", source=name, field="direction",
                             fix="use c, r or l (circumferential, radial, longitudinal)")
        parsed.append((r, t, seg, d, _number(name, r, "strain", row["strain"])))
    times = np.unique([p[1] for p in parsed])
    strains = np.full((times.size, N_SEGMENTS, 3), np.nan)
    for r, t, seg, d, v in parsed:
        k = int(np.searchsorted(times, t))
        j = DIRECTIONS.index(d)
        if np.isfinite(strains[k, seg - 1, j]):
            raise InputError(f"row {r}: time {t:g}, segment {seg}, direction {d} given twice", source=name,
                             field="strain", fix="keep one value per time, segment and direction")
        strains[k, seg - 1, j] = v
    return times, strains


def read_pressure_volume(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times, pressure_kPa, volume_mL) from a ``time,pressure_kPa,volume_mL`` CSV (sorted by time)."""
    name, rows = _read_rows(path, VOLUME_COLUMNS)
    times, p, v = [], [], []
    for r, row in rows:
        t = _number(name, r, "time", row["time"])
        if t in times:
            raise InputError(f"row {r}: time {t:g} given twice", source=name, field="time",
                             fix="one row per time point")
        pk = _number(name, r, "pressure_kPa", row["pressure_kPa"])
        if pk < 0:
            raise InputError(f"row {r}: negative pressure {pk:g} kPa", source=name, field="pressure_kPa",
                             fix="cavity pressures are >= 0 kPa (1 mmHg = 0.1333 kPa)")
        vm = _number(name, r, "volume_mL", row["volume_mL"], allow_empty=True)
        if np.isfinite(vm) and vm <= 0:
            raise InputError(f"row {r}: volume {vm:g} mL must be positive", source=name, field="volume_mL")
        times.append(t)
        p.append(pk)
        v.append(vm)
    order = np.argsort(times)
    return np.asarray(times)[order], np.asarray(p)[order], np.asarray(v)[order]


def read_scar_fractions(path) -> dict[int, float]:
    """{segment: fraction of scar in [0, 1]} from a ``segment,scar_fraction`` CSV (segments not listed: 0).

    The per-segment scar burden of late-gadolinium-enhancement MRI (thesis Fig. 4.2); a percentage column
    must be divided by 100 first.
    """
    name, rows = _read_rows(path, SCAR_COLUMNS)
    out: dict[int, float] = {}
    for r, row in rows:
        seg = _segment(name, r, row["segment"])
        if seg in out:
            raise InputError(f"row {r}: segment {seg} given twice", source=name, field="segment",
                             fix="one row per segment")
        v = _number(name, r, "scar_fraction", row["scar_fraction"])
        if not 0.0 <= v <= 1.0:
            raise InputError(f"row {r}: scar fraction {v:g} outside [0, 1]", source=name, field="scar_fraction",
                             fix="give the fraction of the segment volume that is scar (a percentage / 100)")
        out[seg] = v
    return out


def write_scar_fractions(path, fractions: dict[int, float]) -> None:
    """Write a ``segment,scar_fraction`` CSV (atomically) for segments 1-17."""
    rows = ["segment,scar_fraction"] + [f"{s},{float(fractions.get(s, 0.0))!r}" for s in range(1, N_SEGMENTS + 1)]
    atomic_write_text(path, "\n".join(rows) + "\n")


def load_measurements(strains_path, volumes_path) -> LVMeasurements:
    """Join the strain and pressure/volume files over the time points of the pressure file."""
    ts, eps = read_strains(strains_path)
    tv, p, v = read_pressure_volume(volumes_path)
    strains = np.full((tv.size, N_SEGMENTS, 3), np.nan)
    for k, t in enumerate(ts):
        hit = np.flatnonzero(np.isclose(tv, t, rtol=0, atol=1e-9 * max(1.0, abs(t))))
        if hit.size == 0:
            raise InputError(f"time {t:g} of the strains has no row in {volumes_path}", source=str(strains_path),
                             field="time", fix="give the pressure of every time point that has strains")
        strains[hit[0]] = eps[k]
    return LVMeasurements(tv, p, v, strains, source=f"{strains_path} + {volumes_path}")


__all__ = ["LVMeasurements", "read_strains", "read_pressure_volume", "load_measurements", "read_scar_fractions",
           "write_scar_fractions", "DIRECTIONS", "N_SEGMENTS", "STRAIN_COLUMNS", "VOLUME_COLUMNS", "SCAR_COLUMNS"]
