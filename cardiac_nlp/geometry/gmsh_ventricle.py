"""Truncated prolate-ellipsoid ventricles meshed by gmsh: unstructured, graded towards the apex.

The structured generator (:func:`~cardiac_nlp.geometry.ventricle.prolate_ellipsoid`) sweeps rings about the
apex, so its elements stretch along the meridians away from the apex and the apex cap is a fan of cells around
one vertex.  This module builds the same wall -- the solid between the endocardial and epicardial ellipsoids
(r_s, r_s, r_l) of an :class:`~cardiac_nlp.geometry.ventricle.EllipsoidGeometry`, cut by its base plane -- with
the OpenCASCADE kernel of gmsh (two dilated spheres, their difference, intersected with the half-space below
the base) and meshes it with Frontal-Delaunay surfaces and a Delaunay volume, optimised (gmsh + Netgen),
with isotropic elements of size ``size`` (mm) that shrink to ``size * apex_ratio`` at the apex (a linear
distance ramp over ``apex_radius``), so the region that deforms most is resolved without a singular cap.

Every boundary vertex lies on the exact surfaces; facets are tagged ``base`` (10), ``endo`` (30), ``epi``
(40) from the geometry (base plane; endocardium/epicardium by the transmural coordinate), both apexes are mesh
vertices, and the result is a :class:`~cardiac_nlp.geometry.ventricle.Ventricle` with the parametric
coordinates (t, u, v) of every vertex -- a drop-in replacement for the structured mesh (fibres, segments,
benchmarks).  Meshing is deterministic (one gmsh thread, fixed options).

:data:`GMSH_LAND_LEVELS` are the element sizes of the Land et al. (2015) refinement study.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError, MeshError
from ..mesh.tetmesh import TetMesh
from .ventricle import FACET_NAMES, GEOMETRIES, EllipsoidGeometry, Ventricle

#: element size (mm) per refinement level of the gmsh Land ventricle
GMSH_LAND_LEVELS = {0: 3.0, 1: 2.2, 2: 1.6, 3: 1.15, 4: 0.85}


def gmsh_ellipsoid(geometry: str | EllipsoidGeometry = "land2015", size: float = 2.0, *,
                   apex_ratio: float = 0.5, apex_radius: float | None = None, optimize: bool = True) -> Ventricle:
    """Mesh the truncated ellipsoid wall with gmsh (element size ``size`` mm, ``size * apex_ratio`` at the apex,
    growing linearly over ``apex_radius`` mm, default half the endocardial long radius)."""
    if isinstance(geometry, str):
        if geometry not in GEOMETRIES:
            raise InputError(f"unknown ventricle geometry '{geometry}'", field="geometry",
                             fix=f"choose one of {', '.join(GEOMETRIES)} or pass an EllipsoidGeometry")
        geometry = GEOMETRIES[geometry]
    g = geometry
    if not (np.isfinite(size) and size > 0):
        raise InputError(f"mesh size must be positive (got {size})", field="size", fix="give a size in mm, e.g. 2")
    if not (0 < apex_ratio <= 1):
        raise InputError(f"apex_ratio must lie in (0, 1] (got {apex_ratio})", field="apex_ratio")
    wall = min(g.r_short_epi - g.r_short_endo, g.r_long_epi - g.r_long_endo)
    if size > 4 * wall:
        raise InputError(f"mesh size {size} mm is coarser than 4 wall thicknesses ({wall:g} mm)", field="size",
                         fix=f"use a size below {4 * wall:g} mm")
    apex_radius = float(apex_radius if apex_radius is not None else 0.5 * g.r_long_endo)
    points, cells = _mesh_with_gmsh(g, float(size), float(apex_ratio), apex_radius, optimize)
    return _ventricle_from_arrays(g, points, cells, {"mesher": "gmsh", "size_mm": float(size),
                                                    "apex_ratio": float(apex_ratio), "apex_radius_mm": apex_radius})


def gmsh_land2015_ventricle(refinement: int = 0) -> Ventricle:
    """The Land et al. (2015) ellipsoid meshed by gmsh at level ``refinement`` of :data:`GMSH_LAND_LEVELS`."""
    if refinement not in GMSH_LAND_LEVELS:
        raise InputError(f"gmsh refinement level {refinement} is not defined", field="refinement",
                         fix=f"choose one of {sorted(GMSH_LAND_LEVELS)}")
    return gmsh_ellipsoid("land2015", GMSH_LAND_LEVELS[refinement])


def _mesh_with_gmsh(g: EllipsoidGeometry, size: float, apex_ratio: float, apex_radius: float,
                    optimize: bool) -> tuple[np.ndarray, np.ndarray]:
    import gmsh

    own = not gmsh.isInitialized()
    if own:
        gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.model.add("ventricle")
        occ = gmsh.model.occ
        outer = occ.addSphere(0, 0, 0, 1.0)
        occ.dilate([(3, outer)], 0, 0, 0, g.r_short_epi, g.r_short_epi, g.r_long_epi)
        inner = occ.addSphere(0, 0, 0, 1.0)
        occ.dilate([(3, inner)], 0, 0, 0, g.r_short_endo, g.r_short_endo, g.r_long_endo)
        shell, _ = occ.cut([(3, outer)], [(3, inner)])
        r = 2 * max(g.r_short_epi, g.r_long_epi)
        box = occ.addBox(-r, -r, -2 * r, 2 * r, 2 * r, 2 * r + g.z_trunc)
        wall, _ = occ.intersect(shell, [(3, box)])
        if g.z_shift:
            occ.translate(wall, 0, 0, g.z_shift)
        occ.synchronize()
        # the poles of the dilated spheres are geometry vertices: the apexes become mesh vertices
        apexes = [tag for _, tag in gmsh.model.getEntities(0)
                  if min(np.linalg.norm(np.asarray(gmsh.model.getValue(0, tag, [])) - a) for a in
                         (g.endo_apex, g.epi_apex)) <= 1e-9 * g.r_long_epi]
        if len(apexes) != 2:
            raise MeshError(f"gmsh geometry has {len(apexes)} apex vertices instead of 2")
        field = gmsh.model.mesh.field
        dist = field.add("Distance")
        field.setNumbers(dist, "PointsList", apexes)
        ramp = field.add("Threshold")
        field.setNumber(ramp, "InField", dist)
        field.setNumber(ramp, "SizeMin", size * apex_ratio)
        field.setNumber(ramp, "SizeMax", size)
        field.setNumber(ramp, "DistMin", 0.0)
        field.setNumber(ramp, "DistMax", apex_radius)
        field.setAsBackgroundMesh(ramp)
        for name, value in (("Mesh.MeshSizeExtendFromBoundary", 0), ("Mesh.MeshSizeFromPoints", 0),
                            ("Mesh.MeshSizeFromCurvature", 0), ("Mesh.Algorithm", 6), ("Mesh.Algorithm3D", 1),
                            ("Mesh.Optimize", 1 if optimize else 0), ("Mesh.OptimizeNetgen", 1 if optimize else 0),
                            ("Mesh.ElementOrder", 1), ("Mesh.RandomFactor", 1e-9)):
            gmsh.option.setNumber(name, value)
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        etypes, _, enodes = gmsh.model.mesh.getElements(3)
    except Exception as exc:  # gmsh raises plain Exceptions with its log message
        raise MeshError(f"gmsh could not mesh the ventricle ({exc})") from exc
    finally:
        if own:
            gmsh.finalize()
        else:
            gmsh.model.remove()
    if not len(etypes) or etypes[0] != 4:
        raise MeshError("gmsh returned no linear tetrahedra for the ventricle")
    index = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    index[tags.astype(np.int64)] = np.arange(len(tags))
    cells = index[np.asarray(enodes[0], dtype=np.int64).reshape(-1, 4)]
    points = np.asarray(coords, float).reshape(-1, 3)
    used = np.unique(cells)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return points[used], remap[cells]


def _ventricle_from_arrays(g: EllipsoidGeometry, points: np.ndarray, cells: np.ndarray, info: dict) -> Ventricle:
    mesh = TetMesh(points, cells)
    mesh.fix_orientation()
    bnd = mesh.boundary_facets()
    coords = g.coordinates(points)
    scale = g.r_long_epi
    on_base = np.abs(points[:, 2] - g.base_z) <= 1e-9 * scale
    markers = np.where(coords[bnd, 0].mean(axis=1) < 0.5, FACET_NAMES["endo"], FACET_NAMES["epi"])
    markers[np.all(on_base[bnd], axis=1)] = FACET_NAMES["base"]
    mesh.facets = bnd
    mesh.facet_markers = markers
    mesh.facet_names = dict(FACET_NAMES)
    size = info.get("size_mm")
    mesh.source = f"gmsh_ellipsoid({g.name}, size={size:g} mm, apex_ratio={info.get('apex_ratio'):g})"
    mesh.validate()
    apex = [int(np.argmin(np.linalg.norm(points - a, axis=1))) for a in (g.endo_apex, g.epi_apex)]
    for k, a in zip(apex, (g.endo_apex, g.epi_apex)):
        if np.linalg.norm(points[k] - a) > 1e-9 * scale:
            raise MeshError(f"the gmsh ventricle has no vertex at the apex {a.tolist()}")
    res = dict(info, n_vertices=mesh.n_vertices, n_cells=mesh.n_cells)
    return Ventricle(mesh, g, coords, res, endo_apex_vertex=apex[0], epi_apex_vertex=apex[1])
