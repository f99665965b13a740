"""``cardiac-nlp lv``: left-ventricle geometry, fibres, AHA segments and passive inflation.

* ``lv mesh``    -- generate a truncated prolate-ellipsoid LV (presets) or import your own tetrahedral mesh
  with endo/epi/base facet markers; compute rule-based fibres (Laplace/LDRB), AHA-17 segments and the local
  (c, r, l) directions; write VTU + XDMF with the fields for ParaView, the bare mesh as gmsh .msh, and a JSON
  summary.  Every mesh file carries the endo/epi/base facet markers, so ``--mesh lv/lv.msh`` (or .vtu, .xdmf)
  reads it back, also after editing it in gmsh or ParaView.
* ``lv inflate`` -- passive inflation with the thesis's boundary conditions (u_z = 0 on the base, basal
  springs, endocardial pressure; Paper II eq. 3.3): cavity volume (eq. 3.13) and AHA-segment strains
  (eq. 3.11) per pressure step, with the deformed mesh as VTU/XDMF and a figure.
"""
from __future__ import annotations

import json

from cardiac_nlp.cli.context import add_output_options, positive_int
from cardiac_nlp.errors import InputError, MeshError


def _add_mesh_options(p) -> None:
    g = p.add_argument_group("geometry")
    g.add_argument("--mesh", metavar="FILE", help="your own tetrahedral mesh (.msh, .vtu, .xdmf) with facet "
                                                  "markers; default: a generated ellipsoid")
    g.add_argument("--markers", metavar="endo=T,epi=T,base=T",
                   help="facet tags of an imported mesh when the file has no marker names")
    g.add_argument("--fix-orientation", action="store_true",
                   help="repair inverted tetrahedra of an imported mesh (swap two vertices of each)")
    g.add_argument("--geometry", default="human", help="generated geometry: human or land2015 (default human)")
    g.add_argument("--size", default="small", help="generated mesh size: small (~700 vertices), medium "
                                                   "(~2,700), large (~10,000) (default small)")
    g.add_argument("--alpha-endo", type=float, default=60.0, help="fibre helix angle at the endocardium (deg)")
    g.add_argument("--alpha-epi", type=float, default=-60.0, help="fibre helix angle at the epicardium (deg)")


def _markers(text: str | None) -> dict | None:
    if not text:
        return None
    out = {}
    for item in text.split(","):
        name, _, tag = item.partition("=")
        try:
            out[name.strip()] = int(tag)
        except ValueError:
            raise InputError(f"bad marker '{item}'", field="markers",
                             fix="write e.g. --markers endo=30,epi=40,base=10") from None
    return out


#: the command line's wording of the mesh repairs that :func:`cardiac_nlp.mesh.io.read_mesh` takes as keywords
CLI_REMEDIES = {
    "marker_names": "name the facet groups in the file (gmsh physical names), or pass "
                    "--markers endo=T,epi=T,base=T with the file's facet tags",
    "fix_orientation": "re-mesh, or pass --fix-orientation to swap two vertices of each inverted cell",
}


def cli_mesh_error(exc: MeshError) -> MeshError:
    """``exc`` with its fix in command-line terms (``--markers``, ``--fix-orientation``)."""
    fix = CLI_REMEDIES.get(exc.remedy)
    if fix is None:
        return exc
    return MeshError(exc.problem, source=exc.source, field=exc.field, fix=fix, remedy=exc.remedy)


def _load(args):
    """The LV geometry of the mesh options: mesh aligned with the base at z = 0, fibres, segments, directions."""
    from cardiac_nlp.experiments.lv.model import load_geometry

    try:
        return load_geometry(args.mesh, markers=_markers(args.markers), geometry=args.geometry, size=args.size,
                             alpha_endo=args.alpha_endo, alpha_epi=args.alpha_epi,
                             fix_orientation=args.fix_orientation)
    except MeshError as exc:
        raise cli_mesh_error(exc) from None


def mesh_handler(args, ctx) -> dict:
    import numpy as np

    from cardiac_nlp.mechanics.observations import CavityVolume
    from cardiac_nlp.mesh.io import write_fields, write_mesh
    from cardiac_nlp.runtime.checkpoint import atomic_write_json

    g = _load(args)
    mesh, fib, seg, crl, info = g.mesh, g.fibres, g.segments, g.directions, dict(g.info)
    vol = CavityVolume(mesh, "endo", base_point=(0, 0, 0))
    info["cavity_volume_mL"] = vol.value_ml(np.zeros(vol.space.n_dofs))
    info["facet_markers"] = dict(sorted(mesh.facet_names.items()))
    with ctx.output_dir(args.out, overwrite=args.overwrite) as out:
        fields = {"fibre": fib[:, 0], "sheet": fib[:, 1], "sheet_normal": fib[:, 2], "aha_segment": seg,
                  "circumferential": crl[:, 0], "radial": crl[:, 1], "longitudinal": crl[:, 2]}
        write_fields(out / "lv.vtu", mesh, fields)
        write_fields(out / "lv.xdmf", mesh, fields)
        write_mesh(out / "lv.msh", mesh)
        atomic_write_json(out / "summary.json", info)
    info["out"] = str(args.out)
    return info


def inflate_handler(args, ctx) -> dict:
    import numpy as np

    from cardiac_nlp.experiments.lv.model import cavity_volume, lv_mechanics, segment_strains
    from cardiac_nlp.experiments.parameter_sets import get_parameter_set
    from cardiac_nlp.materials.laws import get_law
    from cardiac_nlp.mechanics.newton import ContinuationSolver
    from cardiac_nlp.mesh.io import write_fields
    from cardiac_nlp.reports.mesh_figures import plot_deformed_mesh
    from cardiac_nlp.runtime.checkpoint import atomic_write_json

    law = get_law(args.law)
    if args.params.strip().startswith("{"):
        try:
            params = json.loads(args.params)
        except json.JSONDecodeError as exc:
            raise InputError(f"--params is not valid JSON ({exc.msg})", field="params") from None
    else:
        params = get_parameter_set(args.params, law.name)
    law.check_parameters(params, source="--params")
    if not (args.pressure > 0) or not np.isfinite(args.pressure):
        raise InputError(f"--pressure must be a positive number of kPa, got {args.pressure}", field="pressure")
    if args.spring < 0:
        raise InputError("--spring must be >= 0 kPa/mm", field="spring")
    g = _load(args)
    mesh, fib, seg, info = g.mesh, g.fibres, g.segments, dict(g.info)
    pb = lv_mechanics(g, params, law=law.name, spring=args.spring, quadrature_degree=4)
    vol = cavity_volume(pb)
    strain = segment_strains(pb, g)
    solver = ContinuationSolver(pb, max_increment={"pressure:endo": args.pressure / args.steps})
    rows = [{"pressure_kPa": 0.0, "volume_mL": vol.value_ml(pb.zero_state())}]
    w = None
    bar = ctx.progress(total=args.steps, desc="pressure steps")
    for k in range(1, args.steps + 1):
        p = args.pressure * k / args.steps
        res = solver.solve({"pressure:endo": [p]}, w)
        w = res.w
        rows.append({"pressure_kPa": p, "volume_mL": vol.value_ml(w), "newton_iterations": res.iterations})
        bar.update(1)
    bar.close()
    eps = strain.values(w).reshape(len(strain.segment_ids), -1)
    seg_rows = [{"segment": s, "circumferential": e[0], "radial": e[1], "longitudinal": e[2]}
                for s, e in zip(strain.segment_ids, eps)]
    result = {**info, "law": law.name, "params": params, "pressure_kPa": args.pressure, "spring_kPa_mm": args.spring,
              "dofs": pb.space.n_dofs, "pv": rows, "end_volume_mL": rows[-1]["volume_mL"],
              "segment_strains": seg_rows}
    with ctx.output_dir(args.out, overwrite=args.overwrite) as out:
        u = pb.space.vertex_displacement(w)
        fields = {"w": w, "fibre": fib[:, 0], "aha_segment": seg}
        write_fields(out / "inflated.vtu", mesh, fields)
        write_fields(out / "inflated.xdmf", mesh, fields)
        plot_deformed_mesh(mesh, u, out / "inflated.png", surfaces=("epi",),
                           title=f"passive inflation to {args.pressure:g} kPa ({law.name})")
        atomic_write_json(out / "result.json", result)
    return {k: v for k, v in result.items() if k != "segment_strains"} | {"out": str(args.out)}


def register(subparsers) -> None:
    p = subparsers.add_parser("lv", help="left-ventricle meshes, fibres, AHA segments and passive inflation",
                              description=__doc__)
    sub = p.add_subparsers(title="subcommands", metavar="SUBCOMMAND")
    m = sub.add_parser("mesh", help="generate or import an LV mesh with fibres and AHA segments",
                       description="Generate (or import) an LV mesh; write fibres, AHA-17 segments and (c, r, l) "
                                   "directions to VTU/XDMF for ParaView, the mesh to gmsh .msh (all with the facet "
                                   "markers, readable with --mesh), and a JSON summary.")
    _add_mesh_options(m)
    add_output_options(m)
    m.set_defaults(handler=mesh_handler)
    f = sub.add_parser("inflate", help="passive inflation: pressure-volume curve and AHA segment strains",
                       description="Passive inflation with base u_z = 0, basal springs and endocardial pressure "
                                   "(thesis eq. 3.3).")
    _add_mesh_options(f)
    f.add_argument("--law", default="ho-ti", help="material law: ho-ti (default), ho, guccione")
    f.add_argument("--params", default="ho2009", help="parameter set name or JSON (kPa)")
    f.add_argument("--pressure", type=float, default=1.0, help="end-diastolic pressure (kPa, default 1.0)")
    f.add_argument("--steps", type=positive_int, default=5, help="pressure steps (default 5)")
    f.add_argument("--spring", type=float, default=1.0, help="basal spring stiffness (kPa/mm, default 1.0)")
    add_output_options(f)
    f.set_defaults(handler=inflate_handler)
