"""Left-ventricle geometry: truncated prolate-ellipsoid meshes, rule-based fibres, AHA segments.

* :mod:`.ventricle` -- :func:`prolate_ellipsoid` (presets ``human`` / ``land2015``, sizes small/medium/large),
  :func:`land2015_ventricle`, :class:`EllipsoidGeometry` (analytic parametrisation, volumes, inverse map);
* :mod:`.gmsh_ventricle` -- :func:`gmsh_ellipsoid` (the same wall meshed by gmsh, graded towards the apex),
  :func:`gmsh_land2015_ventricle` (levels :data:`GMSH_LAND_LEVELS`);
* :mod:`.fibres` -- LDRB-style :func:`rule_based_fibres` from P1 Laplace solves, :func:`local_frame`,
  :func:`analytic_fibres` (Land et al. 2015 problem 3 rule), :func:`helix_angle`;
* :mod:`.aha` -- :func:`aha_segments` (17 segments per cell), :func:`local_directions` (c, r, l),
  :func:`lv_axes`, :func:`align_to_base`.
"""
from .ventricle import (EllipsoidGeometry, GEOMETRIES, SIZES, LAND_LEVELS, Ventricle, prolate_ellipsoid,
                        land2015_ventricle, FACET_NAMES)
from .gmsh_ventricle import gmsh_ellipsoid, gmsh_land2015_ventricle, GMSH_LAND_LEVELS
from .fibres import (rule_based_fibres, local_frame, analytic_fibres, analytic_frame, helix_angle,
                     transmural_coordinate, apicobasal_coordinate, solve_laplace, p1_stiffness)
from .aha import aha_segments, segment_volumes, local_directions, lv_axes, align_to_base, SEGMENT_NAMES

__all__ = ["EllipsoidGeometry", "GEOMETRIES", "SIZES", "LAND_LEVELS", "Ventricle", "prolate_ellipsoid",
           "land2015_ventricle", "FACET_NAMES", "gmsh_ellipsoid", "gmsh_land2015_ventricle", "GMSH_LAND_LEVELS", "rule_based_fibres", "local_frame", "analytic_fibres",
           "analytic_frame", "helix_angle", "transmural_coordinate", "apicobasal_coordinate", "solve_laplace",
           "p1_stiffness", "aha_segments", "segment_volumes", "local_directions", "lv_axes", "align_to_base",
           "SEGMENT_NAMES"]
