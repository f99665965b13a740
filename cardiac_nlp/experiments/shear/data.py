"""Simple-shear measurements of myocardium: loading, validation, interpolation and Gauss sampling.

The experiment (Dokos et al. 2002, thesis section 2.2.5): a 3 mm x 3 mm x 3 mm cube is sheared in six
modes ``FS, FN, SF, SN, NF, NS`` (first letter: normal of the displaced face; second: direction of the
shift; F fibre, S sheet, N sheet-normal).  For each mode the data are the shear force on the top plate as
a function of the amount of shear ``c`` in ``[0, C^{ij}]``.

Accepted CSV layouts (header required, column names case-insensitive, extra columns ignored, ``#``
comment lines and blank lines skipped):

* ``mode, shear, stress_kPa`` -- shear stress in kPa, converted to force with the face area;
* ``mode, shear, force_mN``   -- shear force in mN (both value columns may be present if they agree,
  which is what :meth:`ShearData.to_csv` writes);
* ``x, y, mode``              -- the Dokos digitisation: ``x`` = shear, ``y`` = stress in kPa.

Units: kPa x mm^2 = mN, so with the default 9 mm^2 face force_mN = 9 x stress_kPa.

The misfit of the thesis (eq. 2.15) samples each curve at the G Gauss-Legendre points of ``[0, C^{ij}]``
(:meth:`ShearData.gauss_points`); :meth:`ShearData.relative_gauss_error` is the eps_rel of eq. 2.18 that
says how well G points represent the full data.

Every problem with a file is reported as a one-line :class:`~cardiac_nlp.errors.InputError` naming the
file, the line and column, and the fix.
"""
from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

from cardiac_nlp.errors import InputError

#: The six shear modes, in the canonical order used for reports.
MODES: tuple[str, ...] = ("FS", "FN", "SF", "SN", "NF", "NS")
#: Face area of the 3 mm cube, mm^2.
DEFAULT_FACE_AREA_MM2 = 9.0
#: Name that :func:`load_shear_data` (and CLI options taking a shear file) resolve to the packaged data.
BUILTIN_DOKOS = "builtin:dokos2002"
BUILTIN_DOKOS_PATH = Path(__file__).resolve().parents[2] / "data" / "dokos2002_fig6_shear.csv"

_FORMATS_HINT = "the header must be 'mode,shear,stress_kPa', 'mode,shear,force_mN' or 'x,y,mode'"
_MODES_HINT = "use one of " + ", ".join(MODES)
# Relative tolerance for the agreement of force_mN with stress_kPa x area when a file has both columns.
_COLUMN_AGREEMENT_RTOL = 1e-6


class ShearCurve(NamedTuple):
    """One mode's data, sorted by shear: ``shear`` (dimensionless) and ``force_mN`` (read-only arrays)."""

    shear: np.ndarray
    force_mN: np.ndarray


class ShearData:
    """Force-versus-shear curves of a simple-shear experiment, one :class:`ShearCurve` per mode.

    Parameters
    ----------
    curves:
        ``{mode: (shear, force_mN)}``; modes case-insensitive; points are sorted by shear.
    face_area_mm2:
        Area of the sheared face, used to convert between stress (kPa) and force (mN).
    source:
        Where the data came from (file path), used in messages.
    """

    def __init__(self, curves: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                 face_area_mm2: float = DEFAULT_FACE_AREA_MM2, source: str = "<memory>"):
        if not (isinstance(face_area_mm2, (int, float)) and math.isfinite(face_area_mm2)
                and face_area_mm2 > 0):
            raise InputError(f"face area must be a positive number of mm^2, got {face_area_mm2!r}",
                             source=source, field="face_area_mm2", fix="the Dokos cubes have 9 mm^2 faces")
        self.face_area_mm2 = float(face_area_mm2)
        self.source = str(source)
        given: dict[str, ShearCurve] = {}
        for raw_mode, (shear, force) in curves.items():
            mode = str(raw_mode).strip().upper()
            if mode not in MODES:
                raise InputError(f"unknown shear mode {raw_mode!r}", source=self.source, field="mode",
                                 fix=_MODES_HINT)
            if mode in given:
                raise InputError(f"mode {mode} given twice", source=self.source, field="mode")
            given[mode] = self._make_curve(mode, shear, force)
        if not given:
            raise InputError("no shear data", source=self.source, fix="give at least one mode")
        self.curves: dict[str, ShearCurve] = {m: given[m] for m in MODES if m in given}

    def _make_curve(self, mode: str, shear, force) -> ShearCurve:
        shear = np.asarray(shear, dtype=float).ravel()
        force = np.asarray(force, dtype=float).ravel()
        if shear.shape != force.shape:
            raise InputError(f"mode {mode}: {shear.size} shear values but {force.size} forces",
                             source=self.source, field="mode")
        if shear.size < 2:
            raise InputError(f"mode {mode} has {shear.size} point(s); at least 2 are needed to interpolate",
                             source=self.source, field="mode", fix=f"add data for {mode} or drop the mode")
        if not (np.all(np.isfinite(shear)) and np.all(np.isfinite(force))):
            raise InputError(f"mode {mode} contains NaN or infinite values", source=self.source,
                             field="mode")
        if np.any(shear < 0):
            raise InputError(f"mode {mode} has negative shear {shear.min():g}", source=self.source,
                             field="shear", fix="only positive shear displacements are used; drop them")
        if shear.max() <= 0:
            raise InputError(f"mode {mode} has no positive shear", source=self.source, field="shear")
        order = np.argsort(shear, kind="stable")
        shear, force = shear[order], force[order]
        shear.flags.writeable = False
        force.flags.writeable = False
        return ShearCurve(shear, force)

    # -- basic views ---------------------------------------------------------------------------------------

    @property
    def modes(self) -> tuple[str, ...]:
        """Modes present, in canonical order."""
        return tuple(self.curves)

    @property
    def max_shear(self) -> dict[str, float]:
        """``C^{ij}`` of every mode: the largest shear measured."""
        return {m: float(c.shear[-1]) for m, c in self.curves.items()}

    def _curve(self, mode: str) -> ShearCurve:
        key = str(mode).strip().upper()
        if key not in self.curves:
            raise InputError(f"mode {mode!r} is not in the data (present: {', '.join(self.modes)})",
                             source=self.source, field="mode")
        return self.curves[key]

    def stress_kPa(self, mode: str) -> np.ndarray:
        """Shear stress of ``mode`` at its data points (force / face area)."""
        return self._curve(mode).force_mN / self.face_area_mm2

    def _anchored(self, mode: str) -> tuple[np.ndarray, np.ndarray]:
        """The curve with the unloaded state (0, 0) prepended when the data start above zero shear."""
        curve = self._curve(mode)
        if curve.shear[0] > 0:
            return np.concatenate([[0.0], curve.shear]), np.concatenate([[0.0], curve.force_mN])
        return np.asarray(curve.shear), np.asarray(curve.force_mN)

    # -- interpolation and integration rules -----------------------------------------------------------------

    def interpolate(self, mode: str, c) -> np.ndarray | float:
        """Force (mN) of ``mode`` at shear ``c`` in ``[0, C^{ij}]`` by linear interpolation.

        Between 0 and the first datum the curve is interpolated from the unloaded state (zero shear, zero
        force), as the specimen is unloaded at zero shear.
        """
        xs, ys = self._anchored(mode)
        c_arr = np.asarray(c, dtype=float)
        top = xs[-1]
        if np.any(~np.isfinite(c_arr)) or np.any(c_arr < 0) or np.any(c_arr > top * (1 + 1e-12)):
            raise InputError(f"shear {c!r} outside the data range [0, {top:g}] of mode {mode}",
                             source=self.source, field="shear")
        value = np.interp(c_arr, xs, ys)
        return float(value) if value.ndim == 0 else value

    def gauss_points(self, mode: str, G: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """G-point Gauss-Legendre rule on ``[0, C^{ij}]``: shears ``c_k``, weights ``w_k``, data force at c_k."""
        if isinstance(G, bool) or not isinstance(G, (int, np.integer)) or G < 1:
            raise InputError(f"the number of Gauss points must be a positive integer, got {G!r}",
                             field="gauss_points", fix="the thesis uses 40")
        top = float(self._curve(mode).shear[-1])
        x, w = np.polynomial.legendre.leggauss(int(G))
        c_k = 0.5 * top * (x + 1.0)
        w_k = 0.5 * top * w
        return c_k, w_k, np.asarray(self.interpolate(mode, c_k), dtype=float)

    def gauss_norm(self, G: int) -> float:
        """The misfit (2.15) with a zero model: ``sqrt(sum_modes sum_k w_k t_data(c_k)^2)`` in mN."""
        total = 0.0
        for mode in self.modes:
            _, w_k, t_k = self.gauss_points(mode, G)
            total += float(np.sum(w_k * t_k ** 2))
        return math.sqrt(total)

    def midpoint_norm(self) -> float:
        """Midpoint-rule approximation of (2.17) with a zero model over the full data, in mN.

        The partition of ``[0, C^{ij}]`` is given by the data points themselves (plus the unloaded origin);
        on each interval the squared linearly interpolated force is taken at the interval midpoint.
        """
        total = 0.0
        for mode in self.modes:
            xs, ys = self._anchored(mode)
            mid = 0.5 * (ys[:-1] + ys[1:])
            total += float(np.sum(np.diff(xs) * mid ** 2))
        return math.sqrt(total)

    def relative_gauss_error(self, G: int) -> float:
        """eps_rel of eq. 2.18: ``|I_gauss(G) - I_mid| / I_mid`` with a zero model."""
        reference = self.midpoint_norm()
        return abs(self.gauss_norm(G) - reference) / reference

    # -- output ---------------------------------------------------------------------------------------------

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write ``mode,shear,force_mN,stress_kPa`` (exact float round trip); returns the path."""
        from cardiac_nlp.runtime.checkpoint import atomic_write_text

        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(["mode", "shear", "force_mN", "stress_kPa"])
        for mode, curve in self.curves.items():
            for c, f in zip(curve.shear, curve.force_mN):
                writer.writerow([mode, repr(float(c)), repr(float(f)), repr(float(f) / self.face_area_mm2)])
        return atomic_write_text(path, buffer.getvalue())

    def summary(self) -> dict:
        """Plain-data description (for the CLI and logs)."""
        return {
            "source": self.source,
            "face_area_mm2": self.face_area_mm2,
            "points": int(sum(c.shear.size for c in self.curves.values())),
            "modes": [{"mode": m, "points": int(c.shear.size), "max_shear": float(c.shear[-1]),
                       "max_force_mN": float(np.max(c.force_mN)),
                       "max_stress_kPa": float(np.max(c.force_mN)) / self.face_area_mm2}
                      for m, c in self.curves.items()],
        }

    def __repr__(self) -> str:
        counts = ", ".join(f"{m}:{c.shear.size}" for m, c in self.curves.items())
        return f"ShearData({self.source!r}, face_area_mm2={self.face_area_mm2:g}, points {counts})"


# ----------------------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------------------

def load_builtin_dokos(face_area_mm2: float = DEFAULT_FACE_AREA_MM2) -> ShearData:
    """The packaged Dokos et al. (2002) Fig. 6 digitisation (see ``cardiac_nlp/data/README.md``)."""
    return load_shear_data(BUILTIN_DOKOS_PATH, face_area_mm2=face_area_mm2)


def load_shear_data(source: str | os.PathLike, *, face_area_mm2: float = DEFAULT_FACE_AREA_MM2) -> ShearData:
    """Read and validate a shear CSV file (or :data:`BUILTIN_DOKOS`) into :class:`ShearData`."""
    if str(source) == BUILTIN_DOKOS:
        return load_builtin_dokos(face_area_mm2)
    path = Path(source)
    text = _read_text(path)
    return _parse(text, str(path), face_area_mm2)


def _read_text(path: Path) -> str:
    name = str(path)
    if not path.exists():
        raise InputError("file not found", source=name,
                         fix=f"check the path, or use '{BUILTIN_DOKOS}' for the packaged Dokos data")
    if path.is_dir():
        raise InputError("is a folder, not a CSV file", source=name, fix="pass the CSV file inside it")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"not a UTF-8 text file (byte {exc.start})", source=name,
                         fix="save the data as a UTF-8 CSV") from None
    except PermissionError:
        raise InputError("permission denied", source=name, fix="make the file readable") from None


class _Layout(NamedTuple):
    """Column indices of a recognised header (``stress``/``force`` None when absent)."""

    mode: int
    shear: int
    stress: int | None
    force: int | None
    names: tuple[str, ...]


def _looks_like_data(cells: list[str]) -> bool:
    def numeric(cell: str) -> bool:
        try:
            float(cell)
            return True
        except ValueError:
            return False
    return any(numeric(c) for c in cells) or any(c.upper() in MODES for c in cells)


def _parse_header(cells: list[str], where: str) -> _Layout:
    names = tuple(c.strip().lower() for c in cells)
    seen: set[str] = set()
    for name in names:
        if name in seen and name:
            raise InputError(f"column '{name}' appears twice in the header", source=where, field=name,
                             fix="keep one column of each name")
        seen.add(name)
    index = {name: i for i, name in enumerate(names)}
    dokos = {"x", "y"} & seen
    modern = {"shear", "stress_kpa", "force_mn"} & seen
    if dokos and modern:
        raise InputError(f"header mixes the 'x,y,mode' layout with {', '.join(sorted(modern))}",
                         source=where, field="header", fix=_FORMATS_HINT)
    if dokos:
        missing = [c for c in ("x", "y", "mode") if c not in index]
        if missing:
            raise InputError(f"missing column(s) {', '.join(missing)}", source=where, field="header",
                             fix=_FORMATS_HINT)
        return _Layout(index["mode"], index["x"], index["y"], None, names)
    missing = [c for c in ("mode", "shear") if c not in index]
    if "stress_kpa" not in index and "force_mn" not in index:
        missing.append("stress_kPa or force_mN")
    if missing:
        problem = f"missing column(s) {', '.join(missing)} (header is '{','.join(cells)}')"
        if _looks_like_data(cells):
            problem = f"the first line '{','.join(cells)}' is data, not a header"
        raise InputError(problem, source=where, field="header", fix=_FORMATS_HINT)
    return _Layout(index["mode"], index["shear"], index.get("stress_kpa"), index.get("force_mn"), names)


def _number(cell: str, where: str, column: str) -> float:
    text = cell.strip()
    if not text:
        raise InputError("empty cell", source=where, field=column, fix="fill in a number or delete the row")
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"not a number: {text!r}", source=where, field=column,
                         fix="use a plain decimal number such as 0.25") from None
    if not math.isfinite(value):
        raise InputError(f"{text!r} is not a finite number", source=where, field=column,
                         fix="delete the row or replace the value")
    return value


def _parse(text: str, name: str, face_area_mm2: float) -> ShearData:
    if not text.strip():
        raise InputError("file is empty", source=name, fix=_FORMATS_HINT + ", followed by data rows")
    try:
        rows = list(_rows(text))
    except csv.Error as exc:
        raise InputError(f"not a valid CSV file ({exc})", source=name, fix=_FORMATS_HINT) from None
    if not rows:
        raise InputError("file holds only comments or blank lines", source=name, fix=_FORMATS_HINT)
    header_line, header = rows[0]
    layout = _parse_header(header, f"{name}, line {header_line}")
    column = layout.names
    points: dict[str, tuple[list[float], list[float]]] = {}
    for line, cells in rows[1:]:
        where = f"{name}, line {line}"
        if tuple(c.strip().lower() for c in cells) == layout.names:
            raise InputError("the header is repeated here (two files concatenated?)", source=where,
                             field="header", fix="delete the repeated header line")
        if len(cells) != len(layout.names):
            raise InputError(f"expected {len(layout.names)} cells like the header, found {len(cells)}",
                             source=where, field="row", fix="check for missing or extra commas")
        mode = cells[layout.mode].strip().upper()
        if not mode:
            raise InputError("empty cell", source=where, field=column[layout.mode], fix=_MODES_HINT)
        if mode not in MODES:
            raise InputError(f"unknown shear mode {cells[layout.mode].strip()!r}", source=where,
                             field=column[layout.mode], fix=_MODES_HINT)
        shear = _number(cells[layout.shear], where, column[layout.shear])
        if shear < 0:
            raise InputError(f"negative shear {shear:g}", source=where, field=column[layout.shear],
                             fix="only positive shear displacements are used; delete the row")
        stress = None if layout.stress is None else _number(cells[layout.stress], where,
                                                            column[layout.stress])
        if layout.force is not None:
            force = _number(cells[layout.force], where, column[layout.force])
            if stress is not None:
                expected = stress * face_area_mm2
                if abs(force - expected) > _COLUMN_AGREEMENT_RTOL * max(1.0, abs(force), abs(expected)):
                    raise InputError(
                        f"ambiguous: force_mN={force:g} but stress_kPa x {face_area_mm2:g} mm^2 = "
                        f"{expected:g}", source=where, field="force_mN",
                        fix="keep only one of the stress_kPa / force_mN columns, or give the right face area")
        else:
            force = stress * face_area_mm2
        shears, forces = points.setdefault(mode, ([], []))
        shears.append(shear)
        forces.append(force)
    if not points:
        raise InputError("no data rows below the header", source=name, fix="add rows such as 'FS,0.1,0.5'")
    for mode, (shears, _) in points.items():
        if len(shears) < 2:
            raise InputError(f"mode {mode} has only {len(shears)} point; at least 2 are needed to interpolate",
                             source=name, field=column[layout.mode],
                             fix=f"add data for {mode} or delete its row")
    return ShearData({m: (np.array(s), np.array(f)) for m, (s, f) in points.items()},
                     face_area_mm2=face_area_mm2, source=name)


def _rows(text: str):
    """Yield ``(line number, cells)`` of non-blank, non-comment CSV rows."""
    reader = csv.reader(io.StringIO(text))
    for cells in reader:
        if not cells or all(not c.strip() for c in cells):
            continue
        if cells[0].lstrip().startswith("#"):
            continue
        yield reader.line_num, cells
