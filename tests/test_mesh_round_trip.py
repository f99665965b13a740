"""Every mesh the tool writes reads back with its facet markers: generate -> write -> read -> inflate.

The meshes are written the way the commands write them (``write_mesh`` for .msh, ``write_fields`` with the
fibre, segment and state fields for .vtu and .xdmf), read back by ``read_mesh``/``load_geometry``, and the
passive inflation on the read mesh must equal the one on the generated mesh to round-off.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from cardiac_nlp.cli.main import main
from cardiac_nlp.errors import MeshError
from cardiac_nlp.experiments.lv.model import load_geometry
from cardiac_nlp.fem import TaylorHoodSpace
from cardiac_nlp.mesh import TetMesh
from cardiac_nlp.mesh.io import read_mesh, write_fields, write_mesh

#: a coarse ellipsoid (134 vertices) keeps the inflations cheap
COARSE = (6, 12, 1)


@pytest.fixture(scope="module")
def coarse():
    return load_geometry(resolution=COARSE)


def _facet_set(mesh: TetMesh) -> dict:
    """Marked facets as {their corner coordinates: tag} (independent of the vertex numbering)."""
    corners = np.round(mesh.points[mesh.facets], 9)
    return {tuple(sorted(map(tuple, c.tolist()))): int(tag) for c, tag in zip(corners, mesh.facet_markers)}


def _write_like_the_commands(path, g):
    if path.suffix == ".msh":
        return write_mesh(path, g.mesh)
    state = np.linspace(0.0, 1e-3, TaylorHoodSpace(g.mesh).n_dofs)
    return write_fields(path, g.mesh, {"fibre": g.fibres[:, 0], "sheet": g.fibres[:, 1], "aha_segment": g.segments,
                                       "w": state})


@pytest.mark.parametrize("ext", ["msh", "vtu", "xdmf"])
def test_written_meshes_read_back_with_markers_names_and_geometry(tmp_path, coarse, ext):
    path = _write_like_the_commands(tmp_path / f"lv.{ext}", coarse)
    back = read_mesh(path, required=("endo", "epi", "base"))
    m = coarse.mesh
    np.testing.assert_array_equal(back.points, m.points)  # binary VTU/HDF5 and %.16e ASCII are exact
    np.testing.assert_array_equal(back.cells, m.cells)
    assert back.facet_names == m.facet_names == {"base": 10, "endo": 30, "epi": 40}
    assert _facet_set(back) == _facet_set(m)
    g = load_geometry(path)
    np.testing.assert_allclose(g.mesh.points, m.points, atol=1e-12)
    np.testing.assert_allclose(g.fibres, coarse.fibres, atol=1e-10)
    np.testing.assert_array_equal(g.segments, coarse.segments)


def test_fields_files_show_cell_values_on_the_marked_triangles(tmp_path, coarse):
    import meshio

    out = meshio.read(write_fields(tmp_path / "lv.vtu", coarse.mesh, {"aha_segment": coarse.segments}))
    assert [c.type for c in out.cells] == ["tetra", "triangle"]
    tri_seg = np.asarray(out.cell_data["aha_segment"][1])
    np.testing.assert_array_equal(tri_seg, coarse.segments[coarse.mesh.facet_cells()])
    np.testing.assert_array_equal(out.cell_data["markers"][1], coarse.mesh.facet_markers)
    with pytest.raises(MeshError, match="cell data may not be called 'markers'"):
        write_fields(tmp_path / "bad.vtu", coarse.mesh, {"markers": coarse.segments})
    with pytest.raises(MeshError, match="fields cannot be stored in .msh files"):
        write_fields(tmp_path / "bad.msh", coarse.mesh, {"aha_segment": coarse.segments})


def test_a_mesh_saved_again_by_gmsh_reads_back(tmp_path, coarse):
    """The .msh file opens in gmsh with its physical names, and gmsh's own re-save (format 4.1) reads back."""
    gmsh = pytest.importorskip("gmsh")
    path = write_mesh(tmp_path / "lv.msh", coarse.mesh)
    resaved = tmp_path / "edited.msh"
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Verbosity", 0)
        gmsh.open(str(path))
        names = {gmsh.model.getPhysicalName(d, t): (d, t) for d, t in gmsh.model.getPhysicalGroups()}
        gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
        gmsh.write(str(resaved))
    finally:
        gmsh.finalize()
    assert {k: v for k, v in names.items() if v[0] == 2} == {"base": (2, 10), "endo": (2, 30), "epi": (2, 40)}
    back = read_mesh(resaved, required=("endo", "epi", "base"))
    assert back.facet_names == coarse.mesh.facet_names
    assert _facet_set(back) == _facet_set(coarse.mesh)
    np.testing.assert_allclose(np.sort(back.points, axis=0), np.sort(coarse.mesh.points, axis=0), atol=1e-12)
    np.testing.assert_allclose(back.volume(), coarse.mesh.volume(), rtol=1e-12)


def test_a_mesh_moved_and_saved_again_by_vtk_reads_back(tmp_path, coarse):
    """ParaView's reader and writer (VTK's XML, compressed appended data) keep the markers and their names;
    the moved mesh is aligned again to the same geometry."""
    vtk = pytest.importorskip("vtk")
    path = _write_like_the_commands(tmp_path / "lv.vtu", coarse)
    reader = vtk.vtkXMLUnstructuredGridReader()
    reader.SetFileName(str(path))
    reader.Update()
    move = vtk.vtkTransform()
    move.Translate(5.0, -3.0, 2.0)
    move.RotateX(20.0)
    moved = vtk.vtkTransformFilter()
    moved.SetTransform(move)
    moved.SetInputData(reader.GetOutput())
    moved.Update()
    writer = vtk.vtkXMLUnstructuredGridWriter()
    writer.SetFileName(str(tmp_path / "edited.vtu"))
    writer.SetInputData(moved.GetOutput())
    assert writer.Write() == 1
    g = load_geometry(tmp_path / "edited.vtu")
    assert g.mesh.facet_names == coarse.mesh.facet_names
    np.testing.assert_allclose(g.mesh.points, coarse.mesh.points, atol=1e-10)
    np.testing.assert_array_equal(g.segments, coarse.segments)


def _cli(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out) if "--json" in argv else out


def test_cli_mesh_files_feed_lv_inflate_with_identical_results(tmp_path, coarse, capsys, monkeypatch):
    """lv mesh -> lv/lv.{msh,vtu,xdmf} -> lv inflate --mesh ...: the same PV point and strains as the source."""
    monkeypatch.chdir(tmp_path)
    write_mesh(tmp_path / "coarse.msh", coarse.mesh)
    inflate = ["lv", "inflate", "--pressure", "0.2", "--steps", "1", "--json", "--quiet"]
    reference = _cli([*inflate, "--mesh", "coarse.msh", "--out", "inf_ref"], capsys)
    info = _cli(["lv", "mesh", "--mesh", "coarse.msh", "--out", "lv", "--json"], capsys)
    assert info["facet_markers"] == {"base": 10, "endo": 30, "epi": 40}
    for ext in ("msh", "vtu", "xdmf"):
        assert (tmp_path / "lv" / f"lv.{ext}").is_file()
        res = _cli([*inflate, "--mesh", f"lv/lv.{ext}", "--out", f"inf_{ext}"], capsys)
        np.testing.assert_allclose(res["end_volume_mL"], reference["end_volume_mL"], rtol=1e-10)
        assert res["end_volume_mL"] > res["pv"][0]["volume_mL"]  # it did inflate
        ref_strains = json.loads((tmp_path / "inf_ref" / "result.json").read_text())["segment_strains"]
        strains = json.loads((tmp_path / f"inf_{ext}" / "result.json").read_text())["segment_strains"]
        for a, b in zip(strains, ref_strains):
            assert a["segment"] == b["segment"]
            np.testing.assert_allclose([a["circumferential"], a["radial"], a["longitudinal"]],
                                       [b["circumferential"], b["radial"], b["longitudinal"]], rtol=1e-8,
                                       atol=1e-12)
    # the inflated state written by lv inflate is a mesh with markers too
    assert read_mesh(tmp_path / "inf_xdmf" / "inflated.xdmf", required=("endo", "epi", "base")).facet_names == \
        coarse.mesh.facet_names
