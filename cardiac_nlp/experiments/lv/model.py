"""The left-ventricle forward model shared by Papers II and III: geometry, fibres, segments, law, boundaries.

:func:`load_geometry` gives an :class:`LVGeometry` -- a generated truncated prolate ellipsoid (presets
``small`` ~700, ``medium`` ~2,700, ``large`` ~10,000 vertices; ``human`` or ``land2015``) or the user's own
tetrahedral mesh with ``endo``/``epi``/``base`` facet markers, aligned with its base plane at z = 0 -- with
rule-based fibres (helix angle ``alpha_endo`` -> ``alpha_epi``), AHA-17 cell segments and vertex (c, r, l)
directions.

:func:`lv_mechanics` builds the :class:`~cardiac_nlp.mechanics.problem.MechanicsProblem` of thesis eq. 3.3 /
4.4 on it: an isochoric law (default the reduced HO law ``ho-ti``, eq. 3.4), optionally with active strain
gamma (eqs. 3.7-3.9), follower endocardial pressure (input ``pressure:endo``), u_z = 0 on the base and basal
springs k (kPa/mm, input ``spring:base``) in the base plane.  Material parameters and gamma may be
constants or P1 fields (one value per vertex) through the same code path.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from ...geometry.aha import aha_segments, align_to_base, local_directions, segment_volumes
from ...geometry.fibres import rule_based_fibres
from ...geometry.ventricle import prolate_ellipsoid
from ...materials.constitutive import ConstitutiveModel
from ...materials.laws import get_law
from ...mechanics.observations import CavityVolume, RegionalStrain, lv_boundary_conditions
from ...mechanics.problem import MechanicsProblem
from ...mesh.io import read_mesh
from ...mesh.tetmesh import TetMesh

#: thesis Paper II synthetic material (kPa, -): a, b, a_f, b_f of the reduced HO law (§3.2.4)
PAPER2_MATERIAL = {"a": 1.291, "b": 5.0, "a_f": 2.582, "b_f": 5.0}


@dataclass
class LVGeometry:
    """Mesh (base plane at z = 0), vertex fibres (nv, 3, 3) rows (f, s, n), cell AHA segments (nc,) and
    vertex directions (nv, 3, 3) rows (c, r, l)."""

    mesh: TetMesh
    fibres: np.ndarray
    segments: np.ndarray
    directions: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return self.mesh.n_vertices


def load_geometry(mesh_file=None, *, markers: Mapping[str, int] | None = None, geometry: str = "human",
                  size: str | None = "small", resolution: tuple[int, int, int] | None = None,
                  alpha_endo: float = 60.0, alpha_epi: float = -60.0,
                  fix_orientation: bool = False) -> LVGeometry:
    """The LV geometry: ``mesh_file`` (with facet markers, or ``markers`` = {"endo": tag, ...}; inverted cells
    repaired when ``fix_orientation``) or a generated ellipsoid (``geometry``, ``size`` preset or explicit
    ``resolution`` = (n_long, n_circ, n_trans))."""
    if mesh_file:
        mesh = read_mesh(mesh_file, markers, required=("endo", "epi", "base"), fix_orientation=fix_orientation)
        mesh = align_to_base(mesh)[0]
        info = {"source": str(mesh_file)}
    else:
        n_long, n_circ, n_trans = resolution or (None, None, None)
        lv = prolate_ellipsoid(geometry, size, n_long=n_long, n_circ=n_circ, n_trans=n_trans)
        mesh = lv.mesh
        if abs(lv.geometry.base_z) > 0:
            mesh = align_to_base(mesh)[0]
        info = {"source": mesh.source, "geometry": lv.geometry.as_dict()}
    fib = rule_based_fibres(mesh, alpha_endo, alpha_epi)
    seg = aha_segments(mesh)
    crl = local_directions(mesh)
    info.update({"n_vertices": mesh.n_vertices, "n_cells": mesh.n_cells, "wall_volume_mL": mesh.volume() / 1e3,
                 "segment_volumes_mL": (segment_volumes(mesh, seg) / 1e3).tolist(),
                 "alpha_endo_deg": alpha_endo, "alpha_epi_deg": alpha_epi})
    return LVGeometry(mesh, fib, seg, crl, info)


def lv_mechanics(geom: LVGeometry, material: Mapping[str, float | np.ndarray], *, law: str = "ho-ti",
                 active_strain: bool = False, gamma=0.0, spring: float = 1.0, pressure: float = 0.0,
                 quadrature_degree: int = 2) -> MechanicsProblem:
    """The LV mechanics problem (thesis eq. 3.3 / 4.4) on ``geom`` (see the module docstring)."""
    model = ConstitutiveModel(get_law(law), isochoric=True, active_strain=active_strain)
    fields = dict(material)
    if active_strain:
        fields["gamma"] = gamma
    bcs = lv_boundary_conditions(spring=spring, pressure=pressure)
    return MechanicsProblem(geom.mesh, model, fields, fibres=geom.fibres, quadrature_degree=quadrature_degree,
                            **bcs)


def cavity_volume(pb: MechanicsProblem) -> CavityVolume:
    """The cavity volume (eq. 3.13) closed by the base plane z = 0."""
    return CavityVolume(pb, "endo", base_point=(0.0, 0.0, 0.0))


def segment_strains(pb: MechanicsProblem, geom: LVGeometry, *, kind: str = "grad_u", segment_ids=None,
                    F0=None) -> RegionalStrain:
    """Segment-averaged (c, r, l) strains: eq. 3.11 (``grad_u``) or eq. 4.5 (``deformation``, with F0)."""
    return RegionalStrain(pb, geom.segments, geom.directions, kind=kind, segment_ids=segment_ids, F0=F0)


__all__ = ["LVGeometry", "load_geometry", "lv_mechanics", "cavity_volume", "segment_strains", "PAPER2_MATERIAL"]
