"""LV geometry: ellipsoid generator, rule-based fibres, AHA segments, mesh I/O and malformed meshes."""
from __future__ import annotations

import numpy as np
import pytest

from cardiac_nlp.errors import MeshError
from cardiac_nlp.geometry import (GEOMETRIES, aha_segments, align_to_base, analytic_fibres, analytic_frame,
                                  helix_angle, land2015_ventricle, local_directions, lv_axes, prolate_ellipsoid,
                                  rule_based_fibres, segment_volumes, transmural_coordinate)
from cardiac_nlp.geometry.aha import segment_of
from cardiac_nlp.mesh import TetMesh, box_mesh
from cardiac_nlp.mesh.io import read_mesh, write_fields, write_mesh


@pytest.fixture(scope="module")
def land_small():
    return prolate_ellipsoid("land2015", "small")


@pytest.fixture(scope="module")
def human_small():
    return prolate_ellipsoid("human", "small")


# ------------------------------------------------------------------------------------------------ generator
@pytest.mark.parametrize("size, lo, hi", [("small", 600, 800), ("medium", 2400, 3000)])
def test_size_presets(size, lo, hi):
    lv = prolate_ellipsoid("human", size)
    assert lo <= lv.mesh.n_vertices <= hi
    assert set(lv.mesh.facet_names) == {"endo", "epi", "base"}


@pytest.mark.slow
def test_large_preset():
    lv = prolate_ellipsoid("human", "large")
    assert 9000 <= lv.mesh.n_vertices <= 11000


@pytest.mark.parametrize("name", ["land2015", "human"])
def test_surfaces_lie_on_the_analytic_ellipsoids(name):
    lv = prolate_ellipsoid(name, "small")
    g, m = lv.geometry, lv.mesh
    for marker, t in (("endo", 0.0), ("epi", 1.0)):
        v = m.vertices_of(marker)
        rs, rl = g.radii(t)
        X = m.points[v]
        r = (X[:, 0] ** 2 + X[:, 1] ** 2) / rs ** 2 + ((X[:, 2] - g.z_shift) / rl) ** 2
        np.testing.assert_allclose(r, 1.0, atol=1e-12)
        assert X[:, 2].max() <= g.base_z + 1e-12
    np.testing.assert_allclose(m.points[m.vertices_of("base"), 2], g.base_z, atol=1e-12)
    np.testing.assert_allclose(m.points[lv.endo_apex_vertex], g.endo_apex)
    np.testing.assert_allclose(m.points[lv.epi_apex_vertex], g.epi_apex)
    # outward facets: the base normal points to +z, the endocardial normals into the cavity
    tri = m.points[m.facets[m.facets_of("base")]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(n[:, 2] > 0)
    tri = m.points[m.facets[m.facets_of("endo")]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = tri.mean(axis=1)
    inward = np.einsum("ij,ij->i", n, c * [1, 1, 0] + [0, 0, 1e-9]) < 0
    assert inward.mean() > 0.99
    # inverse map recovers the structured coordinates
    tuv = g.coordinates(m.points)
    np.testing.assert_allclose(tuv[:, 0], lv.t, atol=1e-9)


def test_land_geometry_parameters():
    g = GEOMETRIES["land2015"]
    assert g.base_z == 5.0
    np.testing.assert_allclose(g.u_base(0.0), -np.arccos(5 / 17))
    np.testing.assert_allclose(g.u_base(1.0), -np.arccos(5 / 20))
    np.testing.assert_allclose(g.point(0.0, -np.pi, 0.0), [0, 0, -17], atol=1e-12)
    h = GEOMETRIES["human"]
    assert h.base_z == 0.0 and 100e3 < h.cavity_volume() < 150e3


def test_wall_volume_converges():
    g = GEOMETRIES["land2015"]
    errs = [abs(land2015_ventricle(k).mesh.volume() / g.wall_volume() - 1) for k in (0, 1, 2, 3)]
    assert errs[0] > errs[1] > errs[2] > errs[3] and errs[3] < 1e-2
    assert errs[2] / errs[3] > 2.0  # second order in h (h shrinks by 1.5 per level)


# ------------------------------------------------------------------------------------------------ fibres
def test_rule_based_fibres_are_orthonormal_frames(human_small):
    fib = rule_based_fibres(human_small.mesh)
    assert fib.shape == (human_small.mesh.n_vertices, 3, 3)
    G = np.einsum("nik,njk->nij", fib, fib)
    np.testing.assert_allclose(G, np.broadcast_to(np.eye(3), G.shape), atol=1e-10)
    t = transmural_coordinate(human_small.mesh)
    assert t.min() >= -1e-12 and t.max() <= 1 + 1e-12


def test_helix_angle_profile_on_the_analytic_ellipsoid(land_small):
    m, g = land_small.mesh, land_small.geometry
    fib, c = rule_based_fibres(m, 90.0, -90.0, return_coordinates=True)
    frame, t_param = analytic_frame(m.points, g)
    h = helix_angle(fib, frame)
    off_apex = np.hypot(m.points[:, 0], m.points[:, 1]) > 3.0
    # against the rule evaluated at the Laplace transmural coordinate: the frame is right
    d = (h - (90 - 180 * c["t"]) + 90) % 180 - 90
    assert np.abs(d).mean() < 2.0
    assert np.abs(d[off_apex]).max() < 15.0
    # against the analytic Land rule (parametric t differs from the Laplace t by up to ~0.15)
    fa = analytic_fibres(m.points, g)
    ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", fib[:, 0], fa[:, 0])), 0, 1)))
    assert ang.mean() < 7.0
    # the default +60/-60 rule on the endo- and epicardium
    fib60 = rule_based_fibres(m)
    h60 = helix_angle(fib60, frame)
    endo, epi = m.vertices_of("endo"), m.vertices_of("epi")
    ok = off_apex
    assert np.abs(h60[endo][ok[endo]] - 60).max() < 10.0 and np.abs(h60[endo] - 60).mean() < 2.0
    assert np.abs(h60[epi][ok[epi]] + 60).max() < 10.0 and np.abs(h60[epi] + 60).mean() < 2.0


def test_analytic_fibres_follow_the_land_rule():
    g = GEOMETRIES["land2015"]
    pts = g.point(np.array([0.0, 0.5, 1.0]), np.array([-2.0, -2.0, -2.0]), np.array([0.3, 0.3, 0.3]))
    fib = analytic_fibres(pts, g)
    du, dv = g.tangents(np.array([0.0, 0.5, 1.0]), -2.0, 0.3)
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)  # noqa: E731
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", fib[:, 0], np.stack([unit(du[0]), unit(dv[1]),
                                                                                   unit(du[2])]))), 1, atol=1e-9)
    G = np.einsum("nik,njk->nij", fib, fib)
    np.testing.assert_allclose(G, np.broadcast_to(np.eye(3), G.shape), atol=1e-10)


def test_fibres_feed_the_mechanics_problem(human_small):
    from cardiac_nlp.materials import ConstitutiveModel, get_law
    from cardiac_nlp.mechanics.problem import MechanicsProblem
    fib = rule_based_fibres(human_small.mesh, 40.0, -50.0)
    model = ConstitutiveModel(get_law("ho-ti"), isochoric=True)
    pb = MechanicsProblem(human_small.mesh, model, dict(a=1.0, b=5.0, a_f=1.0, b_f=5.0), fibres=fib)
    assert pb.fibres.shape == (pb.cq.dx.size, 9)
    np.testing.assert_allclose(np.linalg.norm(pb.fibres[:, :3], axis=1), 1.0)



def test_fibres_at_the_points_around_the_apex_and_across_a_one_layer_wall(human_small):
    """Rule-based fibres turn by 360 degrees about the long axis at the apex, so vertex fibres of an apical cell
    can be nearly opposite; interpolated as directors they leave the wall less than plainly averaged (the few
    such points).  A turning field -- the 120 degree helix across the single layer of a coarse mesh -- keeps the
    plain interpolation bit for bit."""
    from cardiac_nlp.fem import CellQuadrature
    from cardiac_nlp.mechanics.problem import fibres_at_points
    from cardiac_nlp.mesh import TetMesh

    def out_of_wall(mesh, fib, plain):
        cq = CellQuadrature(mesh, np.zeros((mesh.n_cells, 10), int), degree=4)
        if plain:
            cq.p1_directors_at_points = cq.p1_at_points
        f = fibres_at_points(fib, mesh, cq)[:, :3]
        frame, _ = analytic_frame(cq.points.reshape(-1, 3), GEOMETRIES["human"])
        return f, np.degrees(np.arcsin(np.clip(np.abs(np.einsum("nx,nx->n", f, frame[:, 1])), 0, 1)))

    mesh = human_small.mesh
    fib = rule_based_fibres(mesh)
    _, directors = out_of_wall(mesh, fib, plain=False)
    _, plain = out_of_wall(mesh, fib, plain=True)
    assert np.median(directors) < 2.0 and directors.max() < plain.max() - 10
    assert (directors > 30).sum() < (plain > 30).sum()
    one_layer = prolate_ellipsoid("human", None, n_long=4, n_circ=8, n_trans=1).mesh
    assert isinstance(one_layer, TetMesh)
    fib1 = rule_based_fibres(one_layer)
    cells = one_layer.cells  # endocardial and epicardial fibres of a cell 120 degrees apart: negative cosines
    assert (np.einsum("cax,cbx->cab", fib1[cells, 0], fib1[cells, 0]) < 0).any(axis=(1, 2)).all()
    f_dir, _ = out_of_wall(one_layer, fib1, plain=False)
    f_plain, _ = out_of_wall(one_layer, fib1, plain=True)
    np.testing.assert_array_equal(f_dir, f_plain)

# ------------------------------------------------------------------------------------------------ AHA
@pytest.mark.parametrize("name", ["land2015", "human"])
def test_aha_segments_have_sensible_volumes(name):
    m = prolate_ellipsoid(name, "small").mesh
    seg = aha_segments(m)
    assert seg.shape == (m.n_cells,)
    assert set(np.unique(seg)) == set(range(1, 18))
    vol = segment_volumes(m, seg)
    frac = vol / vol.sum()
    assert np.all(frac[:16] > 0.03) and np.all(frac[:16] < 0.10)
    assert 0.005 < frac[16] < 0.08
    np.testing.assert_allclose(frac[:6], frac[:6].mean(), rtol=0.05)  # axisymmetric mesh
    np.testing.assert_allclose(frac[12:16], frac[12:16].mean(), rtol=0.10)


def test_aha_angular_origin_and_rings():
    deg = np.radians([0, 29, 31, 89, 91, 180, 241, 300, 331])  # segment 1 spans [-30, 30) degrees
    np.testing.assert_array_equal(segment_of(np.full(9, 0.1), deg), [1, 1, 2, 2, 3, 4, 5, 6, 1])
    np.testing.assert_array_equal(segment_of(np.full(9, 0.5), deg), [7, 7, 8, 8, 9, 10, 11, 12, 7])
    np.testing.assert_array_equal(segment_of(np.full(4, 0.9), np.radians([0, 90, 180, 270])), [13, 14, 15, 16])
    assert segment_of(np.array([1.05]), np.array([1.0]))[0] == 17
    m = prolate_ellipsoid("human", "small").mesh
    ax = lv_axes(m)
    np.testing.assert_allclose(ax.axis, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(ax.septal, [0, -1, 0], atol=1e-12)  # counter-clockwise seen from the apex
    np.testing.assert_allclose(ax.cavity_depth, 80.0)
    assert segment_of(ax.height(np.array([[30.0, 0, -5]])), ax.angle(np.array([[30.0, 0, -5]])))[0] == 1
    p = np.array([[30 * np.cos(np.pi / 3), -30 * np.sin(np.pi / 3), -5]])
    assert segment_of(ax.height(p), ax.angle(p))[0] == 2


def test_local_directions_and_alignment(human_small):
    m = human_small.mesh
    D = local_directions(m, at="cells")
    G = np.einsum("nik,njk->nij", D, D)
    np.testing.assert_allclose(G, np.broadcast_to(np.eye(3), G.shape), atol=1e-10)
    Dv = local_directions(m)
    endo = m.vertices_of("endo")
    X = m.points[endo]
    off = np.hypot(X[:, 0], X[:, 1]) > 10
    radial = X[off] * [1, 1, 0]
    radial /= np.linalg.norm(radial, axis=1)[:, None]
    assert np.all(np.einsum("ij,ij->i", Dv[endo][off, 1], radial) > 0.3)  # r points out of the cavity
    assert np.all(np.abs(Dv[:, 0, 2]) < 0.05)  # c is horizontal on an axisymmetric wall
    # a rigidly moved copy aligns back to base plane z = 0 with the same segments
    th = 0.4
    R = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    moved = m.copy()
    moved.points = m.points @ R.T + [3.0, -2.0, 7.0]
    back, Rb, c = align_to_base(moved)
    np.testing.assert_allclose(back.points[back.vertices_of("base"), 2], 0.0, atol=1e-9)
    np.testing.assert_allclose(back.points, m.points, atol=1e-9)
    np.testing.assert_array_equal(aha_segments(back), aha_segments(m))


# ------------------------------------------------------------------------------------------------ I/O
@pytest.mark.parametrize("ext", ["msh", "vtu", "xdmf"])
def test_mesh_round_trip_keeps_markers(tmp_path, land_small, ext):
    m = land_small.mesh
    path = write_mesh(tmp_path / f"lv.{ext}", m)
    r = read_mesh(path)
    np.testing.assert_allclose(r.points, m.points)
    np.testing.assert_array_equal(r.cells, m.cells)
    np.testing.assert_array_equal(r.facets, m.facets)
    np.testing.assert_array_equal(r.facet_markers, m.facet_markers)
    assert r.facet_names == m.facet_names
    r2 = read_mesh(path, marker_names={"inner": 30, "outer": 40, "top": 10})
    assert r2.facets_of("inner").size == m.facets_of("endo").size


def test_write_fields_for_paraview(tmp_path, land_small):
    import meshio
    from cardiac_nlp.fem import TaylorHoodSpace
    m = land_small.mesh
    sp_ = TaylorHoodSpace(m)
    fields = {"fibres": rule_based_fibres(m), "aha": aha_segments(m), "w": np.arange(sp_.n_dofs, dtype=float),
              "a": np.ones(m.n_vertices), "u2": np.zeros((sp_.p2.n_nodes, 3))}
    for ext in ("vtu", "xdmf"):
        out = meshio.read(write_fields(tmp_path / f"f.{ext}", m, fields))
        assert {"fibres_f", "fibres_s", "fibres_n", "displacement", "pressure", "a", "u2"} <= set(out.point_data)
        assert out.point_data["displacement"].shape == (m.n_vertices, 3)
        np.testing.assert_array_equal(np.asarray(out.cell_data["aha"][0]).ravel(), fields["aha"])
    with pytest.raises(MeshError):
        write_fields(tmp_path / "bad.vtu", m, {"x": np.ones(7)})


def test_reads_a_gmsh_generated_file(tmp_path):
    gmsh = pytest.importorskip("gmsh")
    path = tmp_path / "box.msh"
    gmsh.initialize(["-v", "0"])
    try:
        gmsh.model.add("box")
        gmsh.model.occ.addBox(0, 0, -1, 1, 1, 1)
        gmsh.model.occ.synchronize()
        surfs = gmsh.model.getEntities(2)
        top = [s[1] for s in surfs if abs(gmsh.model.occ.getCenterOfMass(2, s[1])[2]) < 1e-9]
        rest = [s[1] for s in surfs if s[1] not in top]
        gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, top, 10), "base")
        gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, rest, 40), "epi")
        gmsh.model.addPhysicalGroup(3, [1], 1)
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.5)
        gmsh.model.mesh.generate(3)
        gmsh.write(str(path))
    finally:
        gmsh.finalize()
    m = read_mesh(path, required=("base", "epi"))
    assert m.facet_names == {"base": 10, "epi": 40}
    np.testing.assert_allclose(m.volume(), 1.0)
    np.testing.assert_allclose(m.points[m.vertices_of("base"), 2], 0.0, atol=1e-12)
    assert m.facets.shape[0] == m.boundary_facets().shape[0]


# ------------------------------------------------------------------------------------------------ malformed
def _one_line(err, path=None):
    msg = str(err.value)
    assert "\n" not in msg
    if path is not None:
        assert str(path) in msg
    return msg


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(MeshError) as e:
        read_mesh(tmp_path / "nope.vtu")
    assert "not found" in _one_line(e, tmp_path / "nope.vtu")
    (tmp_path / "mesh.stl").write_text("solid x\nendsolid x\n")
    with pytest.raises(MeshError) as e:
        read_mesh(tmp_path / "mesh.stl")
    _one_line(e)
    bad = tmp_path / "garbage.msh"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(MeshError) as e:
        read_mesh(bad)
    _one_line(e, bad)


def test_non_tetrahedral_meshes_are_rejected(tmp_path):
    import meshio
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1.0]])
    path = tmp_path / "hex.vtu"
    meshio.write(str(path), meshio.Mesh(pts, [("hexahedron", np.arange(8)[None])]))
    with pytest.raises(MeshError) as e:
        read_mesh(path)
    assert "not tetrahedral" in _one_line(e, path) and "hexahedron" in str(e.value)
    surf = tmp_path / "surface.vtu"
    meshio.write(str(surf), meshio.Mesh(pts[:4], [("triangle", np.array([[0, 1, 2], [0, 2, 3]]))]))
    with pytest.raises(MeshError) as e:
        read_mesh(surf)
    _one_line(e, surf)


def test_inverted_cells_and_missing_markers(tmp_path):
    m = box_mesh(2)
    inv = m.copy()
    inv.cells[:3] = inv.cells[:3][:, [1, 0, 2, 3]]
    path = tmp_path / "inverted.vtu"
    write_mesh(path, TetMesh(inv.points, inv.cells, inv.facets, inv.facet_markers, inv.facet_names))
    with pytest.raises(MeshError) as e:
        read_mesh(path)
    assert "inverted" in _one_line(e, path)
    fixed = read_mesh(path, fix_orientation=True)
    assert np.all(fixed.cell_volumes() > 0)
    ok = tmp_path / "box.xdmf"
    write_mesh(ok, m)
    with pytest.raises(MeshError) as e:
        read_mesh(ok, required=("endo",))
    assert "endo" in _one_line(e, ok)
    with pytest.raises(MeshError) as e:
        read_mesh(ok, marker_names={"endo": 99})
    assert "99" in _one_line(e, ok)
    with pytest.raises(MeshError) as e:
        rule_based_fibres(m)
    assert "endo" in _one_line(e)
