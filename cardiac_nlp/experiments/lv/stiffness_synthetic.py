"""Synthetic data of Paper III: a known stress-free LV, its image under pressure and its regional strains.

Thesis §4.3.1 (the homogeneous case): the truth is a mesh at zero pressure with a = a_f = 1.5 kPa and
b = b_f = 5; inflated to p_0 = 0.1 kPa it gives the *image* mesh; the data are the regional strains
diag_crl <F_i F_0^{-1}> - 1 (eq. 4.5) from p_0 to the later pressures (0.2 kPa).  Algorithm 2 must recover
the zero-pressure mesh and the parameters from the image mesh and the strains alone.

Beyond the thesis, a *scar*: on the vertices of the given AHA segments a and a_f are multiplied by
``scar_factors["a"]``, ``["a_f"]`` (default 3) and b, b_f by ``["b"]``, ``["b_f"]`` (default 2), giving P1
fields with a one-element transition at the scar border; the per-segment scar fraction (the volume share of
the segment whose scar indicator is one) is written as the scar CSV, and the segmental averages of the true
fields are the targets of the heterogeneous recovery test.

Consistency that makes an exact recovery possible: the true model uses fibres per cell (rule-based on the
true mesh); the image fibres are their push-forward by the piecewise-linear map true -> image (exactly
invertible per cell, as Algorithm 2 pulls them back); the AHA segments and the (c, r, l) directions of the
strains are those of the image mesh; the image mesh is written already aligned with its base (the same rigid
map is applied to the truth), so reading it back changes nothing.

:func:`make_stiffness_case` builds the case in memory, :func:`write_stiffness_case` writes it as a user
would bring it (``mesh.vtu`` with cell arrays ``fibre``/``sheet``, ``strains.csv``, ``volumes.csv``,
``scar.csv``) plus ``truth/`` (``truth.json``, ``truth.npz``, ``reference.vtu``), and :func:`load_truth`
reads the truth back for ``lv fit-stiffness --truth``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ...errors import InputError
from ...geometry.aha import aha_segments, align_to_base, local_directions
from ...geometry.fibres import rule_based_fibres
from ...mechanics.newton import ContinuationSolver, NewtonOptions
from ...mechanics.observations import RelativeDeformation
from ...mesh.io import write_fields, write_mesh
from ...runtime.checkpoint import atomic_write_json, atomic_write_npz
from .data import N_SEGMENTS, LVMeasurements, write_scar_fractions
from .model import LVGeometry, cavity_volume, load_geometry, lv_mechanics
from .stiffness import DEFAULT_SPRING, PARAMETERS, parameter_name, segment_averages
from .unloading import Truth, cell_map_gradients

#: thesis §4.3.1 truth (kPa, -)
HOMOGENEOUS_TRUTH = {"a": 1.5, "b": 5.0, "a_f": 1.5, "b_f": 5.0}
#: thesis §4.3.1 pressures: image at 0.1 kPa, strains to 0.2 kPa
HOMOGENEOUS_PRESSURES = (0.1, 0.2)
#: the scar case: image at zero pressure (the reference is known) and six pressures up to 2 kPa (15 mmHg,
#: end-diastolic): below ~1 kPa the fibre strains are too small for exp(b_f (I_4f - 1)^2) to differ from
#: linear, and a_f and b_f trade off (measured on the coarse mesh: a_f errors 12 % to 1 kPa, 8 % to 2 kPa)
SCAR_PRESSURES = (0.0, 0.4, 0.8, 1.2, 1.6, 2.0)
DEFAULT_SCAR_FACTORS = {"a": 3.0, "a_f": 3.0, "b": 2.0, "b_f": 2.0}
#: Paper III fibres (thesis §4.2.2)
ALPHA_ENDO, ALPHA_EPI = 40.0, -50.0
#: time between measurement points (s)
TIME_STEP = 0.02


@dataclass
class StiffnessCase:
    """A synthetic Paper III case: the image geometry (what the user has), measurements and the truth."""

    image: LVGeometry
    measurements: LVMeasurements
    truth: Truth
    truth_geometry: LVGeometry
    scar_fractions: dict[int, float] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def scar_indicator(geom: LVGeometry, segments: Sequence[int]) -> np.ndarray:
    """1 on the vertices lying in the given AHA segments (by position), else 0; (nv,)."""
    seg_v = aha_segments(geom.mesh, at="vertices")
    return np.isin(seg_v, np.asarray(list(segments), int)).astype(float)


def scar_fractions(geom: LVGeometry, indicator: np.ndarray) -> dict[int, float]:
    """Volume fraction of each segment covered by the P1 scar indicator (segment average of it)."""
    avg = segment_averages(geom, indicator, range(1, N_SEGMENTS + 1))
    return {s: float(v) for s, v in zip(range(1, N_SEGMENTS + 1), avg)}


def _material(base: Mapping[str, float], indicator: np.ndarray | None, factors: Mapping[str, float]) -> dict:
    out = {}
    for n in PARAMETERS:
        v = float(base[n])
        if indicator is None:
            out[n] = np.array([v])
        else:
            out[n] = v * (1.0 + (float(factors.get(n, 1.0)) - 1.0) * indicator)
    return out


def _cell_fibres(geom: LVGeometry, alpha_endo: float, alpha_epi: float) -> np.ndarray:
    return rule_based_fibres(geom.mesh, alpha_endo, alpha_epi, at="cells")


def make_stiffness_case(*, mesh_file=None, markers=None, geometry: str = "human", size: str = "small",
                        resolution=None, material: Mapping[str, float] | None = None,
                        pressures: Sequence[float] | None = None, spring: float = DEFAULT_SPRING,
                        scar: Sequence[int] = (), scar_factors: Mapping[str, float] | None = None,
                        alpha_endo: float = ALPHA_ENDO, alpha_epi: float = ALPHA_EPI, noise: float = 0.0,
                        seed: int = 0, fix_orientation: bool = False) -> StiffnessCase:
    """The synthetic case (see the module docstring).  ``pressures`` (kPa, increasing; the first is the image
    pressure) default to (0.1, 0.2) without a scar and to (0, 0.4, ..., 2.0) with one; ``noise`` adds
    Gaussian noise of that standard deviation to the strains."""
    base = dict(HOMOGENEOUS_TRUTH)
    for k, v in (material or {}).items():
        base[parameter_name(k)] = float(v)
    for k, v in base.items():
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"material parameter '{k}' must be > 0, got {v}", field=k)
    scar = sorted({int(s) for s in scar})
    bad = [s for s in scar if not 1 <= s <= 16]
    if bad:
        raise InputError(f"scar segment(s) {bad} outside 1-16", field="scar",
                         fix="give AHA segments 1-16 (the apex, 17, is not observed)")
    factors = dict(DEFAULT_SCAR_FACTORS)
    for k, v in (scar_factors or {}).items():
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"scar factor of '{k}' must be > 0", field="scar_factors")
        factors[parameter_name(k)] = float(v)
    if pressures is None:
        pressures = SCAR_PRESSURES if scar else HOMOGENEOUS_PRESSURES
    pressures = np.asarray(list(pressures), float)
    if pressures.size < 2 or np.any(~np.isfinite(pressures)) or np.any(pressures < 0) or \
            np.any(np.diff(pressures) <= 0):
        raise InputError(f"pressures {pressures.tolist()} must be >= 0 kPa, increasing, at least two",
                         field="pressures", fix="e.g. 0.1,0.2")
    if not (np.isfinite(noise) and noise >= 0):
        raise InputError(f"noise must be >= 0, got {noise}", field="noise")

    g0 = load_geometry(mesh_file, markers=markers, geometry=geometry, size=size, resolution=resolution,
                       alpha_endo=alpha_endo, alpha_epi=alpha_epi, fix_orientation=fix_orientation)
    fib_true = _cell_fibres(g0, alpha_endo, alpha_epi)
    indicator = scar_indicator(g0, scar) if scar else None
    mat = _material(base, indicator, factors)
    truth_geom = LVGeometry(g0.mesh, fib_true, g0.segments, g0.directions, dict(g0.info))
    pb = lv_mechanics(truth_geom, mat, spring=spring)
    cs = ContinuationSolver(pb, max_increment={"pressure:endo": 0.1},
                            newton=NewtonOptions(atol=1e-10, rtol=1e-12))
    states, w = [], pb.zero_state()
    start = pb.with_inputs({"pressure:endo": [0.0]})
    for p in pressures:
        if p == 0.0:
            states.append(pb.zero_state())
            continue
        res = cs.solve({"pressure:endo": [p]}, w, start)
        w, start = res.w.copy(), dict(pb.inputs)
        states.append(w)

    # the image: the true mesh moved by the vertex displacement at p_0, fibres pushed forward, then aligned
    u0 = pb.space.vertex_displacement(states[0])
    image_mesh = g0.mesh.copy()
    image_mesh.points = g0.mesh.points + u0
    F = cell_map_gradients(g0.mesh, g0.mesh.points, image_mesh.points)
    fib_image = np.einsum("cij,ckj->cki", F, fib_true)
    image_mesh, R, c = align_to_base(image_mesh)
    fib_image = np.einsum("ij,ckj->cki", R, fib_image)
    f = fib_image[:, 0] / np.linalg.norm(fib_image[:, 0], axis=1)[:, None]
    s = fib_image[:, 1] - np.einsum("ij,ij->i", fib_image[:, 1], f)[:, None] * f
    s /= np.linalg.norm(s, axis=1)[:, None]
    fib_image = np.stack([f, s, np.cross(f, s)], axis=1)
    image_mesh.source = "synthetic image mesh"
    image = LVGeometry(image_mesh, fib_image, aha_segments(image_mesh), local_directions(image_mesh),
                       {"source": "synthetic image mesh", "fibres": "file", "n_vertices": image_mesh.n_vertices,
                        "n_cells": image_mesh.n_cells})
    true_points = (g0.mesh.points - c) @ R.T
    fib_true_aligned = np.einsum("ij,ckj->cki", R, fib_true)

    # strains on the true reference, measured from the image with the image's segments and directions
    obs = RelativeDeformation(pb, image.segments, image.directions, segment_ids=range(1, N_SEGMENTS + 1))
    eps = np.array([obs.values(states[0], w_i) - 1.0 for w_i in states]).reshape(len(states), N_SEGMENTS, 3)
    eps[0] = 0.0
    if noise > 0:
        rng = np.random.default_rng(seed)
        eps[1:] += noise * rng.standard_normal(eps[1:].shape)
    vol = cavity_volume(pb)
    volumes = np.array([vol.value_ml(w_i) for w_i in states])
    times = TIME_STEP * np.arange(pressures.size)
    meas = LVMeasurements(times, pressures, volumes, eps, source="synthetic")
    true_mesh = g0.mesh.copy()
    true_mesh.points = true_points
    truth_geom_aligned = LVGeometry(true_mesh, fib_true_aligned, image.segments, image.directions, dict(g0.info))
    fractions = scar_fractions(truth_geom_aligned, indicator) if scar else {}
    info = {"case": "stiffness", "scar_segments": scar, "scar_factors": factors if scar else {},
            "material": base, "pressures_kPa": pressures.tolist(), "spring_kPa_mm": spring, "noise": noise,
            "seed": seed, "alpha_endo_deg": alpha_endo, "alpha_epi_deg": alpha_epi,
            "n_vertices": image_mesh.n_vertices, "n_cells": image_mesh.n_cells,
            "true_volume_mL": vol.value_ml(pb.zero_state()), "image_volume_mL": float(volumes[0]),
            "image_to_truth_distance_mm": float(np.max(np.linalg.norm(image_mesh.points - true_points, axis=1))),
            "volumes_mL": volumes.tolist()}
    return StiffnessCase(image, meas, Truth(true_points, mat), truth_geom_aligned, fractions, info)


def truth_summary(case: StiffnessCase) -> dict:
    """JSON-able truth: constants or segment averages of the true fields (on the true reference)."""
    g = case.truth_geometry
    out = {"parameters": {}, "segment_averages": {}}
    for n in PARAMETERS:
        v = np.atleast_1d(case.truth.material[n])
        if v.size == 1:
            out["parameters"][n] = float(v[0])
        out["segment_averages"][n] = segment_averages(g, v, range(1, N_SEGMENTS + 1)).tolist()
    return out


def write_stiffness_case(case: StiffnessCase, out: Path) -> dict:
    """Write the case into the folder ``out``; returns the paths (keys mesh, strains, volumes, truth, scar)."""
    out = Path(out)
    img = case.image
    mesh_path = out / "mesh.vtu"
    write_mesh(mesh_path, img.mesh, cell_data={"fibre": img.fibres[:, 0], "sheet": img.fibres[:, 1]})
    case.measurements.write(out / "strains.csv", out / "volumes.csv")
    paths = {"mesh": str(mesh_path), "strains": str(out / "strains.csv"), "volumes": str(out / "volumes.csv")}
    if case.scar_fractions:
        write_scar_fractions(out / "scar.csv", case.scar_fractions)
        paths["scar"] = str(out / "scar.csv")
    tdir = out / "truth"
    tdir.mkdir(parents=True, exist_ok=True)
    nv = img.mesh.n_vertices
    fields = {n: np.broadcast_to(np.atleast_1d(case.truth.material[n]), (nv,)).copy() for n in PARAMETERS}
    ref = case.truth_geometry.mesh
    write_fields(tdir / "reference.vtu", ref, {**fields, "fibres": case.truth_geometry.fibres,
                                               "aha_segment": img.segments})
    atomic_write_npz(tdir / "truth.npz", {"points": case.truth.points,
                                          **{n: np.atleast_1d(case.truth.material[n]) for n in PARAMETERS}})
    atomic_write_json(tdir / "truth.json", {**case.info, **truth_summary(case), "files": {
        "reference": "reference.vtu", "arrays": "truth.npz"}})
    paths["truth"] = str(tdir)
    return paths


def load_truth(path) -> tuple[Truth, dict]:
    """(Truth, truth.json) from a ``truth`` folder or the synthetic case folder that holds it."""
    p = Path(path)
    if (p / "truth" / "truth.json").is_file():
        p = p / "truth"
    if not (p / "truth.json").is_file() or not (p / "truth.npz").is_file():
        raise InputError("not a synthetic truth folder (truth.json and truth.npz missing)", source=str(path),
                         field="truth", fix="pass the folder written by 'lv synthetic --case stiffness' or its truth/")
    try:
        info = json.loads((p / "truth.json").read_text(encoding="utf-8"))
        with np.load(p / "truth.npz", allow_pickle=False) as z:
            points = np.asarray(z["points"], float)
            material = {n: np.asarray(z[n], float) for n in PARAMETERS}
    except (ValueError, KeyError, OSError) as exc:
        raise InputError(f"unreadable truth files ({exc})", source=str(p), field="truth",
                         fix="regenerate them with 'lv synthetic --case stiffness'") from None
    return Truth(points, material), info


__all__ = ["StiffnessCase", "make_stiffness_case", "write_stiffness_case", "load_truth", "truth_summary",
           "scar_indicator", "scar_fractions", "HOMOGENEOUS_TRUTH", "HOMOGENEOUS_PRESSURES", "SCAR_PRESSURES",
           "DEFAULT_SCAR_FACTORS"]
