"""Synthetic contraction data (thesis Paper II §3.2.4) with the Table 3.1 noise model.

Ground truth.  The Paper II material (a = 1.291 kPa, b = 5, a_f = 2.582 kPa, b_f = 5), basal spring
k = 1 kPa/mm, fibres 40 -> -50 degrees, eight measurement points with cavity pressures
{0.93, 2.0, 4.8, 4.8, 3.6, 2.4, 1.2, 0.0} kPa.  The first three are atrial systole (gamma = 0); in the other
five gamma is a Gaussian wave along the normalised apico-basal depth h (0 at the base, 1 at the endocardial
apex), gamma = A exp(-((h - c_i) / width)^2), whose centre c_i travels from the apex (c = 1) to the base
(c = 0) -- case ``contraction``.  Case ``dyssynchronous``: the same wave, but the lateral wall (a smooth
circumferential window s(theta) = exp(kappa (cos(theta - 270 deg) - 1)), AHA angle from the anterior
direction towards the septum) runs ``lag`` points late, gamma = (1 - s) gamma_i + s gamma_{i - lag} -- one
wall contracts while the rest relaxes, the pattern a single global gamma cannot follow (thesis §3.3.3).
Each state is solved by the homotopy Newton method from the previous one; the observations are the cavity
volume (eq. 3.13) and the (c, r, l) strains of the AHA segments (eq. 3.11) relative to the stress-free
reference (the start of atrial systole).

Noise (seeded).  Strains: per segment an additive Gaussian random walk in (c, r, l) whose steps have the
Table 3.1 mean and covariance (speckle-tracking drift per measurement step), W_k = sum_{s <= k} z_s,
z_s ~ N(mu, Sigma).  The cycle closes one step after the last point, back at the reference, where the true
strain is zero and W_{N+1} is pure drift; the linear drift correction of the clinical curves then gives
W_k - (t_k - t_0) / (t_{N+1} - t_0) W_{N+1} (a Gaussian bridge: the mean drift cancels, the covariance
stays).  Volumes: independent N(0, 4.3 mL) (thesis [3, Fig. 3B]).

:func:`synthetic_contraction` returns a :class:`SyntheticContraction` (measurements + truth);
:func:`write_synthetic` writes the files a user would bring (mesh with markers, strains CSV, pressure-volume
CSV) and the ``truth`` folder; :func:`write_contraction_case` / :func:`write_dyssynchronous_case` are the
``lv synthetic --case`` entry points.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ...errors import InputError
from ...runtime.checkpoint import atomic_write_json, atomic_write_npz
from .contraction import (MAX_GAMMA_INCREMENT, MAX_PRESSURE_INCREMENT, PAPER2_FIBRE_ANGLES, ContractionModel,
                          contraction_model, newton_options)
from .data import DIRECTIONS, N_SEGMENTS, LVMeasurements
from .model import PAPER2_MATERIAL
from .strain_weighting import TABLE_3_1_COVARIANCE, cycle_end

#: thesis §3.2.4: cavity pressures of the eight synthetic measurement points (kPa)
PAPER2_PRESSURES = (0.93, 2.0, 4.8, 4.8, 3.6, 2.4, 1.2, 0.0)
#: points of atrial systole (gamma = 0, used for the elastic parameters)
PAPER2_PASSIVE_POINTS = 3
#: Table 3.1: mean (c, r, l) of one step of the strain-noise random walk
TABLE_3_1_MEAN = np.array([0.006, -0.013, 0.01])
#: standard deviation of the volume noise (mL)
VOLUME_NOISE_SD_ML = 4.3
#: default contraction wave: amplitude, width in normalised depth
WAVE_AMPLITUDE = 0.2
WAVE_WIDTH = 0.3
#: dyssynchronous case: centre of the late wall (AHA angle, degrees: lateral), window sharpness, lag (points)
LATE_WALL_ANGLE = 270.0
LATE_WALL_KAPPA = 3.0
LATE_WALL_LAG = 2
CASES = ("contraction", "dyssynchronous")


@dataclass
class SyntheticContraction:
    """Measurements (``clean`` and, with noise, ``noisy``) and the truth of a synthetic cycle."""

    model: ContractionModel
    measurements: LVMeasurements  # what the user gets (noisy if noise was asked)
    clean: LVMeasurements
    gamma: np.ndarray  # (n_t, n_vertices)
    states: np.ndarray  # (n_t, n_dofs)
    n_passive: int
    info: dict = field(default_factory=dict)


def wave_gamma(model: ContractionModel, n_points: int, n_passive: int, *, case: str = "contraction",
               amplitude: float = WAVE_AMPLITUDE, width: float = WAVE_WIDTH, lag: int = LATE_WALL_LAG,
               late_angle: float = LATE_WALL_ANGLE, kappa: float = LATE_WALL_KAPPA) -> np.ndarray:
    """True gamma (n_points, n_vertices): zero in atrial systole, then the apex-to-base wave of ``case``."""
    from ...geometry.aha import lv_axes

    if case not in CASES:
        raise InputError(f"unknown synthetic contraction case '{case}'", field="case", fix=f"use {', '.join(CASES)}")
    mesh = model.geometry.mesh
    axes = lv_axes(mesh)
    h = np.clip(axes.height(mesh.points), 0.0, 1.2)
    n_active = n_points - n_passive
    if n_active < 1:
        raise InputError("no contraction points after atrial systole", field="points")
    centres = np.linspace(1.0, 0.0, n_active) if n_active > 1 else np.array([0.5])

    def sync(k: int) -> np.ndarray:
        if k < 0:
            return np.zeros(mesh.n_vertices)
        return amplitude * np.exp(-((h - centres[k]) / width) ** 2)

    gamma = np.zeros((n_points, mesh.n_vertices))
    if case == "contraction":
        for k in range(n_active):
            gamma[n_passive + k] = sync(k)
        return gamma
    theta = axes.angle(mesh.points)
    s = np.exp(kappa * (np.cos(theta - np.deg2rad(late_angle)) - 1.0))
    for k in range(n_active):
        gamma[n_passive + k] = (1.0 - s) * sync(k) + s * sync(k - lag)
    return gamma


def strain_noise(rng: np.random.Generator, times: Sequence[float], n_segments: int = N_SEGMENTS, *,
                 t_reference: float = 0.0, t_end: float | None = None, mean=TABLE_3_1_MEAN,
                 covariance=TABLE_3_1_COVARIANCE) -> np.ndarray:
    """Drift-corrected random-walk strain noise (n_t, n_segments, 3) (see the module docstring).

    ``t_end``: the time at which the cycle closes (default: one mean step after the last point)."""
    times = np.asarray(times, float)
    n_t = times.size
    if t_end is None:
        t_end = cycle_end(times, t_reference)
    steps = rng.multivariate_normal(np.asarray(mean, float), np.asarray(covariance, float),
                                    size=(n_t + 1, n_segments))  # (n_t + 1, n_seg, 3)
    walk = np.cumsum(steps, axis=0)
    drift = walk[-1]
    frac = (times - t_reference) / (t_end - t_reference)
    return walk[:-1] - frac[:, None, None] * drift[None]


def volume_noise(rng: np.random.Generator, n_t: int, sd_ml: float = VOLUME_NOISE_SD_ML) -> np.ndarray:
    return sd_ml * rng.standard_normal(n_t)


def simulate(model: ContractionModel, pressures: Sequence[float], gamma: np.ndarray, *,
             progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States (n_t, n_dofs), volumes (mL, n_t) and strains (n_t, 17, 3; NaN for segments absent from the mesh)
    along the points, each by the homotopy Newton method from the previous one."""
    from ...mechanics.newton import ContinuationSolver

    pb = model.mechanics
    cs = ContinuationSolver(pb, max_increment={"gamma": MAX_GAMMA_INCREMENT, "pressure:endo": MAX_PRESSURE_INCREMENT},
                            newton=newton_options(atol=1e-9))  # the truth: converged to rounding
    w, start = pb.zero_state(), model.unloaded_inputs()
    states, volumes, strains = [], [], []
    seg_rows = np.asarray(model.segment_ids) - 1
    for k, p in enumerate(pressures):
        res = cs.solve({"gamma": gamma[k], "pressure:endo": np.array([float(p)])}, w, start)
        w, start = res.w.copy(), dict(pb.inputs)
        states.append(w)
        volumes.append(model.volume.value(w) / 1000.0)
        table = np.full((N_SEGMENTS, 3), np.nan)
        table[seg_rows] = model.strain.table(w)
        strains.append(table)
        if progress:
            progress(k)
    return np.array(states), np.array(volumes), np.array(strains)


def synthetic_contraction(*, case: str = "contraction", noise: bool = False, seed: int = 0,
                          pressures: Sequence[float] = PAPER2_PRESSURES, n_passive: int = PAPER2_PASSIVE_POINTS,
                          material: Mapping[str, float] | None = None, spring: float = 1.0,
                          model: ContractionModel | None = None, wave: Mapping[str, Any] | None = None,
                          progress: Callable[[int], None] | None = None, **geometry_options) -> SyntheticContraction:
    """The synthetic cycle of ``case`` on ``model`` (default: :func:`~.contraction.contraction_model` with
    ``geometry_options``, e.g. ``size="medium"``), with the Table 3.1 noise if ``noise``."""
    mat = dict(PAPER2_MATERIAL if material is None else material)
    model = model or contraction_model(material=mat, spring=spring, **geometry_options)
    model.set_material(mat)
    pressures = np.asarray(pressures, float)
    gamma = wave_gamma(model, pressures.size, n_passive, case=case, **dict(wave or {}))
    states, volumes, strains = simulate(model, pressures, gamma, progress=progress)
    times = np.arange(1, pressures.size + 1, dtype=float)
    clean = LVMeasurements(times, pressures, volumes, strains, source=f"synthetic:{case}")
    measured = clean
    if noise:
        rng = np.random.default_rng(seed)
        eps = strains + strain_noise(rng, times)
        vols = volumes + volume_noise(rng, times.size)
        measured = LVMeasurements(times, pressures, vols, eps, source=f"synthetic:{case}+noise")
    info = {"case": case, "noise": bool(noise), "seed": int(seed), "material": mat, "spring_kPa_mm": spring,
            "pressures_kPa": pressures.tolist(), "n_passive": int(n_passive), "times": times.tolist(),
            "fibre_angles_deg": [model.geometry.info.get("alpha_endo_deg", PAPER2_FIBRE_ANGLES[0]),
                                 model.geometry.info.get("alpha_epi_deg", PAPER2_FIBRE_ANGLES[1])],
            "wave": {"amplitude": WAVE_AMPLITUDE, "width": WAVE_WIDTH, **dict(wave or {})},
            "n_vertices": model.n_vertices, "n_cells": model.geometry.mesh.n_cells,
            "volume_noise_sd_mL": VOLUME_NOISE_SD_ML if noise else 0.0,
            "strain_noise_step_mean": TABLE_3_1_MEAN.tolist() if noise else None,
            "strain_noise_step_covariance": TABLE_3_1_COVARIANCE.tolist() if noise else None}
    return SyntheticContraction(model, measured, clean, gamma, states, n_passive, info)


def write_truth(folder, syn: SyntheticContraction) -> dict[str, str]:
    """The truth folder: ``truth.npz`` (gamma, states, clean observations), ``truth.json`` (settings) and
    ``truth.xdmf`` (+ .h5; gamma and displacement per point for ParaView)."""
    from ...mesh.io import write_time_series

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    c = syn.clean
    atomic_write_npz(folder / "truth.npz", {"gamma": syn.gamma, "states": syn.states, "times": c.times,
                                            "pressure_kPa": c.pressure_kPa, "volume_mL": c.volume_mL,
                                            "strains": c.strains})
    atomic_write_json(folder / "truth.json", syn.info)
    space = syn.model.mechanics.space
    steps = [(t, {"gamma": g, "displacement": space.vertex_displacement(w)})
             for t, g, w in zip(c.times, syn.gamma, syn.states)]
    write_time_series(folder / "truth.xdmf", syn.model.geometry.mesh, steps)
    return {"npz": str(folder / "truth.npz"), "json": str(folder / "truth.json"), "xdmf": str(folder / "truth.xdmf")}


@dataclass
class ContractionTruth:
    """The truth of a synthetic cycle as read back by :func:`read_truth`."""

    gamma: np.ndarray
    states: np.ndarray
    times: np.ndarray
    info: dict


def read_truth(folder) -> ContractionTruth:
    """Read a truth folder written by :func:`write_truth` (one-line errors naming the file)."""
    folder = Path(folder)
    npz = folder / "truth.npz"
    if not folder.is_dir():
        raise InputError("truth folder not found", source=str(folder), field="truth",
                         fix="pass the 'truth' folder written by 'cardiac-nlp lv synthetic'")
    if not npz.is_file():
        raise InputError("no truth.npz in the truth folder", source=str(folder), field="truth",
                         fix="pass the 'truth' folder written by 'cardiac-nlp lv synthetic'")
    try:
        with np.load(npz) as z:
            gamma, states, times = z["gamma"], z["states"], z["times"]
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"unreadable truth file ({exc})", source=str(npz), field="truth") from None
    info = {}
    if (folder / "truth.json").is_file():
        try:
            info = json.loads((folder / "truth.json").read_text())
        except ValueError as exc:
            raise InputError(f"invalid JSON ({exc})", source=str(folder / "truth.json")) from None
    return ContractionTruth(np.asarray(gamma, float), np.asarray(states, float), np.asarray(times, float), info)


def write_synthetic(out, syn: SyntheticContraction) -> dict[str, str]:
    """Files a user brings (``mesh.vtu`` with facet markers, ``strains.csv``, ``volumes.csv``) plus the
    ``truth`` folder; returns their paths under the JSON names ``mesh``, ``strains``, ``volumes``, ``truth``."""
    from ...mesh.io import write_mesh

    out = Path(out)
    files = {"mesh": out / "mesh.vtu", "strains": out / "strains.csv", "volumes": out / "volumes.csv",
             "truth": out / "truth"}
    write_mesh(files["mesh"], syn.model.geometry.mesh)
    syn.measurements.write(files["strains"], files["volumes"])
    write_truth(files["truth"], syn)
    return {k: str(v) for k, v in files.items()}


def _case_writer(case: str):
    def write(options: Mapping[str, Any], out: Path, progress: Callable[[int], None] | None = None) -> dict:
        keys = ("mesh", "markers", "size", "resolution", "geometry", "alpha_endo", "alpha_epi")
        geom = {k: options[k] for k in keys if options.get(k) is not None}
        if "mesh" in geom:
            geom["mesh_file"] = geom.pop("mesh")
            geom.pop("size", None)
        elif "resolution" in geom:
            geom["size"] = None
        else:
            geom.setdefault("size", "medium")  # Paper II: ~2,700 vertices
        if options.get("fix_orientation"):
            geom["fix_orientation"] = True
        spring = options.get("spring")
        syn = synthetic_contraction(case=case, noise=bool(options.get("noise")), seed=int(options.get("seed") or 0),
                                    spring=1.0 if spring is None else float(spring), progress=progress, **geom)
        files = write_synthetic(out, syn)
        return {**files, "case": case, "noise": syn.info["noise"], "seed": syn.info["seed"],
                "n_vertices": syn.model.n_vertices, "n_points": int(syn.clean.n_times), "n_passive": syn.n_passive,
                "pressures_kPa": syn.info["pressures_kPa"], "volumes_mL": syn.measurements.volume_mL.tolist(),
                "gamma_max": float(syn.gamma.max())}
    write.__name__ = f"write_{case}_case"
    write.__doc__ = f"``lv synthetic --case {case}``: write the case's files into ``out`` (see the module docstring)."
    return write


write_contraction_case = _case_writer("contraction")
write_dyssynchronous_case = _case_writer("dyssynchronous")

__all__ = ["SyntheticContraction", "ContractionTruth", "synthetic_contraction", "wave_gamma", "strain_noise",
           "volume_noise", "simulate", "write_synthetic", "write_truth", "read_truth", "write_contraction_case",
           "write_dyssynchronous_case", "PAPER2_PRESSURES", "PAPER2_PASSIVE_POINTS", "TABLE_3_1_MEAN",
           "TABLE_3_1_COVARIANCE", "VOLUME_NOISE_SD_ML", "CASES", "DIRECTIONS"]
