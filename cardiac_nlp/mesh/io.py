"""Mesh input/output through meshio: gmsh ``.msh``, VTK ``.vtu``, ``.xdmf`` (+ ``.h5``).

Reading (:func:`read_mesh`).  The volume cells must be tetrahedra (``tetra``; ``tetra10`` is reduced to its
corner vertices); other volume cells raise :class:`~cardiac_nlp.errors.MeshError` naming the file.  Facet
markers come from the ``triangle`` cell block's integer cell data (``gmsh:physical`` for gmsh files, else the
first of ``markers``, ``facet_markers``, ``boundary``, ``medit:ref``, ... or ``marker_key``); marker names come
from the file's field data (gmsh physical names; the ``FieldData``/``Information`` blocks this module writes
into VTU/XDMF files) and from ``marker_names`` (name -> tag, e.g. ``{"endo": 30, "epi": 40, "base": 10}``),
which takes precedence.  Unused points (gmsh geometry points) are dropped, inverted cells raise MeshError
unless ``fix_orientation=True``, and facets are oriented outward.  ``required`` lists marker names that must
tag at least one facet.

Writing.  Every file this module writes is a mesh :func:`read_mesh` reads back with its markers: the
tetrahedra, the marked triangles and their tags in a ``markers`` cell array (``gmsh:physical`` and
``gmsh:geometrical`` in .msh files, ASCII format 2.2, with the names as physical names), and the marker names
(dimension 2 for facets, 3 for cell regions) in a VTU ``FieldData`` block or an XDMF ``Information`` element.
:func:`write_mesh` writes the mesh with optional vertex and cell arrays; :func:`write_fields` writes fields for
ParaView: vertex arrays (n_vertices, ...), P2 displacements ((n_p2_nodes, 3), vertex values kept) or full
Taylor-Hood states (displacement and pressure), fibre frames (n, 3, 3) split into ``<name>_f``, ``<name>_s``,
``<name>_n`` vectors, cell arrays (n_cells, ...) such as AHA segments.  A marked triangle carries the cell
arrays' values of its tetrahedron, so colouring by a cell array looks the same on the surface; ParaView's
Threshold on ``markers`` (or on the cell type) separates the surfaces from the volume.  Fields cannot be
stored in .msh files (write the bare mesh there).
"""
from __future__ import annotations

import contextlib
import io
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import MeshError
from .tetmesh import TetMesh

MARKER_KEYS = ("gmsh:physical", "markers", "facet_markers", "boundary", "boundaries", "medit:ref", "ref",
               "cell_markers", "tags", "physical", "CellEntityIds", "gmsh:geometrical")
SUPPORTED = (".msh", ".vtu", ".xdmf", ".xmf")
VOLUME_TYPES = {"tetra", "tetra10", "hexahedron", "hexahedron20", "hexahedron27", "wedge", "wedge15", "pyramid",
                "pyramid13", "tetra4"}


def _ext(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in SUPPORTED:
        raise MeshError(f"unsupported mesh format '{ext or path.name}'", source=str(path),
                        fix=f"use one of {', '.join(SUPPORTED)}")
    return ext


def _pick_key(cell_data: dict, block: int, marker_key: str | None, source: str):
    if marker_key is not None:
        if marker_key not in cell_data:
            raise MeshError(f"no cell data named '{marker_key}' (found: {', '.join(cell_data) or 'none'})",
                            source=source, fix="pass the right marker_key")
        return marker_key
    for k in MARKER_KEYS:
        if k in cell_data and np.issubdtype(np.asarray(cell_data[k][block]).dtype, np.number):
            return k
    for k, v in cell_data.items():
        if np.asarray(v[block]).ndim == 1 and np.issubdtype(np.asarray(v[block]).dtype, np.integer):
            return k
    return None


def _tag_list(tags) -> str:
    return ", ".join(str(t) for t in sorted(tags)) or "none"


def read_mesh(path, marker_names: Mapping[str, int] | None = None, *, fix_orientation: bool = False,
              required: Sequence[str] = (), marker_key: str | None = None,
              cell_marker_key: str | None = None) -> TetMesh:
    """Read a tetrahedral mesh with marked boundary facets (see the module docstring)."""
    path = Path(path)
    src = str(path)
    ext = _ext(path)
    if not path.is_file():
        raise MeshError("file not found", source=src, fix="check the path")
    import meshio
    fmt = {".msh": "gmsh", ".vtu": "vtu", ".xdmf": "xdmf", ".xmf": "xdmf"}[ext]
    sink = io.StringIO()
    try:
        with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            m = meshio.read(src, file_format=fmt)
    except (Exception, SystemExit) as exc:  # meshio raises many types (and sys.exit on ReadError)
        text = str(exc).strip() if not isinstance(exc, SystemExit) else sink.getvalue().strip()
        msg = " ".join(text.split())[:200] if text else type(exc).__name__
        raise MeshError(f"cannot read {ext} mesh ({msg})", source=src,
                        fix="check that the file is a valid, complete mesh file") from None
    types = [c.type for c in m.cells]
    tet_blocks = [i for i, c in enumerate(m.cells) if c.type in ("tetra", "tetra10")]
    if not tet_blocks:
        other = sorted({t for t in types if t in VOLUME_TYPES}) or sorted(set(types)) or ["no cells"]
        fix = "export linear tetrahedra (gmsh: Mesh.ElementOrder=1, no recombination)"
        if "triangle" in types and not (set(types) & VOLUME_TYPES):
            fix = "export the volume mesh (gmsh: add a volume physical group or set Mesh.SaveAll=1)"
        raise MeshError(f"mesh is not tetrahedral (found {', '.join(other)})", source=src, fix=fix)
    bad = sorted({t for t in types if t in VOLUME_TYPES and t not in ("tetra", "tetra10")})
    if bad:
        raise MeshError(f"mesh mixes tetrahedra with {', '.join(bad)}", source=src,
                        fix="export a purely tetrahedral mesh")
    cells = np.vstack([m.cells[i].data[:, :4] for i in tet_blocks]).astype(np.int64)
    cell_markers = None
    if m.cell_data:
        ck = _pick_key(m.cell_data, tet_blocks[0], cell_marker_key, src)
        if ck is not None:
            cell_markers = np.concatenate([np.asarray(m.cell_data[ck][i]).reshape(-1) for i in tet_blocks])
            cell_markers = cell_markers.astype(np.int64)
            if not np.any(cell_markers):
                cell_markers = None  # an all-zero placeholder (as write_mesh stores for unmarked cells)
    tri_blocks = [i for i, c in enumerate(m.cells) if c.type in ("triangle", "triangle6")]
    facets = np.zeros((0, 3), np.int64)
    markers = np.zeros(0, np.int64)
    if tri_blocks and m.cell_data:
        key = _pick_key(m.cell_data, tri_blocks[0], marker_key, src)
        if key is not None:
            facets = np.vstack([m.cells[i].data[:, :3] for i in tri_blocks]).astype(np.int64)
            markers = np.concatenate([np.asarray(m.cell_data[key][i]).reshape(-1) for i in tri_blocks])
            markers = markers.astype(np.int64)
            keep = markers > 0 if np.any(markers > 0) else np.ones(len(markers), bool)
            facets, markers = facets[keep], markers[keep]
    # drop unused points (gmsh geometry points, P2 nodes of tetra10)
    points = np.asarray(m.points, float)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise MeshError("points must be 3-D coordinates", source=src, fix="export a 3-D mesh")
    if points.shape[1] == 2:
        raise MeshError("mesh is 2-D", source=src, fix="export a 3-D tetrahedral mesh")
    if cells.min() < 0 or cells.max() >= len(points):
        raise MeshError("cell vertex index out of range", source=src, fix="repair the mesh file")
    used = np.zeros(len(points), bool)
    used[cells.ravel()] = True
    if facets.size:
        if facets.min() < 0 or facets.max() >= len(points) or not np.all(used[facets]):
            raise MeshError("a marked triangle uses points that belong to no tetrahedron", source=src,
                            fix="mark boundary triangles of the volume mesh only")
    new = np.cumsum(used) - 1
    points = points[used]
    cells = new[cells]
    facets = new[facets] if facets.size else facets

    names: dict[str, int] = {}
    cell_names: dict[str, int] = {}
    for name, data in (m.field_data or {}).items():
        data = np.atleast_1d(np.asarray(data)).reshape(-1)
        if data.size >= 2 and int(data[1]) == 3:
            cell_names[str(name)] = int(data[0])
        elif data.size == 1 or (data.size >= 2 and int(data[1]) == 2):
            names[str(name)] = int(data[0])
    present = set(np.unique(markers).tolist())
    names = {k: v for k, v in names.items() if v in present}
    if marker_names:
        for k, v in marker_names.items():
            names[str(k)] = int(v)
    mesh = TetMesh(points, cells, facets, markers, names, cell_markers, cell_names, source=src)
    if fix_orientation:
        mesh.fix_orientation()
    mesh.validate()
    for k, v in (marker_names or {}).items():
        if int(v) not in present:
            raise MeshError(f"marker '{k}' (tag {v}) tags no facet (facet tags in the file: "
                            f"{_tag_list(present)})", source=src,
                            fix="check marker_names against the file's facet tags", remedy="marker_names")
    for k in required:
        if k not in mesh.facet_names:
            known = ", ".join(f"{n}={t}" for n, t in sorted(mesh.facet_names.items())) or "none"
            raise MeshError(f"missing facet marker '{k}' (named markers: {known}; facet tags in the file: "
                            f"{_tag_list(present)})", source=src,
                            fix="name the physical groups or pass marker_names={'endo': tag, ...}",
                            remedy="marker_names")
        if mesh.facet_names[k] not in present:
            raise MeshError(f"facet marker '{k}' tags no facet", source=src, fix="check the mesh's markers")
    mesh.orient_facets()
    return mesh


# ------------------------------------------------------------------------------------------------ writing
def _names_xml_vtu(names: Mapping[str, tuple[int, int]]) -> str:
    arrays = "".join(f'<DataArray type="Int64" Name="{k}" NumberOfTuples="2" format="ascii">{v[0]} {v[1]}'
                     f"</DataArray>" for k, v in names.items())
    return f"<FieldData>{arrays}</FieldData>"


def _inject_names(path: Path, ext: str, names: Mapping[str, tuple[int, int]]) -> None:
    """Store marker names in VTU FieldData / an XDMF Information element (meshio reads both back)."""
    if not names:
        return
    if ext == ".vtu":
        text = path.read_text()
        text = text.replace("<UnstructuredGrid>", "<UnstructuredGrid>" + _names_xml_vtu(names), 1)
        path.write_text(text)
    else:
        tree = ET.parse(path)
        grid = tree.getroot().find("Domain/Grid")
        info = ET.Element("Information", Name="Information", Value=str(len(names)))
        main = ET.Element("main")
        for k, (tag, dim) in names.items():
            e = ET.SubElement(main, "map", key=k, dim=str(dim))
            e.text = str(tag)
        info.text = ET.tostring(main, encoding="unicode")
        grid.insert(0, info)
        tree.write(path)


#: cell-data names this module uses for the marker tags (a user array of the same name is refused)
RESERVED_CELL_DATA = ("markers", "gmsh:physical", "gmsh:geometrical")


def write_mesh(path, mesh: TetMesh, point_data: Mapping[str, np.ndarray] | None = None,
               cell_data: Mapping[str, np.ndarray] | None = None) -> Path:
    """Write the tetrahedra and the marked triangles with their tags and names (see the module docstring),
    plus vertex arrays ``point_data`` and per-tetrahedron arrays ``cell_data`` (.vtu and .xdmf only)."""
    import meshio

    path = Path(path)
    ext = _ext(path)
    if ext == ".msh" and (point_data or cell_data):
        # meshio 5.3 cannot round-trip gmsh $NodeData/$ElementData (numpy-2 reprs, per-block splitting)
        raise MeshError("point/cell data cannot be stored in .msh files", source=str(path),
                        fix="write the mesh to .msh and the fields to .vtu or .xdmf (write_fields)")
    nf = len(mesh.facets)
    owner = mesh.facet_cells()
    if np.any(owner < 0):
        k = int(np.flatnonzero(owner < 0)[0])
        raise MeshError(f"marked facet {mesh.facets[k].tolist()} is no face of a tetrahedron", source=str(path),
                        fix="mark boundary triangles of the volume mesh only")
    cm = mesh.cell_markers if mesh.cell_markers is not None else np.zeros(mesh.n_cells, np.int64)
    blocks = [("tetra", mesh.cells)] + ([("triangle", mesh.facets)] if nf else [])
    names = {k: (v, 2) for k, v in mesh.facet_names.items()}
    names.update({k: (v, 3) for k, v in mesh.cell_names.items()})
    cd: dict[str, list] = {}
    if ext == ".msh":
        cm_g = np.where(cm > 0, cm, 1) if mesh.cell_markers is None else cm
        cd["gmsh:physical"] = [cm_g.astype(int)] + ([mesh.facet_markers.astype(int)] if nf else [])
        cd["gmsh:geometrical"] = [cm_g.astype(int)] + ([mesh.facet_markers.astype(int)] if nf else [])
    else:
        cd["markers"] = [cm.astype(np.int64)] + ([mesh.facet_markers.astype(np.int64)] if nf else [])
    for k, v in (cell_data or {}).items():
        v = np.asarray(v)
        if k in RESERVED_CELL_DATA:
            raise MeshError(f"cell data may not be called '{k}' (it holds the marker tags)", source=str(path),
                            fix="rename the array")
        if v.ndim == 0 or v.shape[0] != mesh.n_cells:
            raise MeshError(f"cell data '{k}' has {v.shape[0] if v.ndim else 0} rows for {mesh.n_cells} cells",
                            source=str(path), fix="give one value per tetrahedron")
        cd[k] = [v] + ([v[owner]] if nf else [])  # a facet shows the value of its cell
    pd = {}
    for k, v in (point_data or {}).items():
        v = np.asarray(v)
        if v.ndim == 0 or v.shape[0] != mesh.n_vertices:
            raise MeshError(f"point data '{k}' has {v.shape[0] if v.ndim else 0} rows for {mesh.n_vertices} "
                            f"vertices", source=str(path), fix="give one value per vertex")
        pd[k] = v
    path.parent.mkdir(parents=True, exist_ok=True)
    out = meshio.Mesh(mesh.points, blocks, point_data=pd, cell_data=cd,
                      field_data={k: np.array([v[0], v[1]]) for k, v in names.items()} if ext == ".msh" else {})
    if ext == ".msh":
        meshio.write(str(path), out, file_format="gmsh22", binary=False)
    else:
        meshio.write(str(path), out, file_format="vtu" if ext == ".vtu" else "xdmf")
        _inject_names(path, ext, names)
    return path


def _split_fields(mesh: TetMesh, fields: Mapping[str, np.ndarray]):
    nv, nc = mesh.n_vertices, mesh.n_cells
    pd, cd = {}, {}
    n_nodes = None
    for name, val in fields.items():
        v = np.asarray(val)
        if v.dtype == bool:
            v = v.astype(np.int64)
        if v.ndim == 3 and v.shape[1:] == (3, 3) and v.shape[0] in (nv, nc):
            target = pd if v.shape[0] == nv else cd
            for i, suffix in enumerate("fsn"):
                target[f"{name}_{suffix}"] = np.ascontiguousarray(v[:, i, :], dtype=float)
            continue
        if v.ndim == 1 and v.shape[0] not in (nv, nc):
            if n_nodes is None:
                from ..fem.spaces import P2Space
                n_nodes = P2Space(mesh).n_nodes
            if v.shape[0] == 3 * n_nodes + nv:  # Taylor-Hood state [u, p]
                pd[name if name != "w" else "displacement"] = v[: 3 * n_nodes].reshape(-1, 3)[:nv].astype(float)
                pd[f"{name}_pressure" if name != "w" else "pressure"] = v[3 * n_nodes:].astype(float)
                continue
            if v.shape[0] == 3 * n_nodes:
                v = v.reshape(-1, 3)
        if v.ndim >= 1 and v.shape[0] == nv:
            pd[name] = v
        elif v.ndim >= 1 and v.shape[0] == nc:
            cd[name] = v
        elif v.ndim == 2 and v.shape[0] > nv:  # P2 nodal field: vertices come first
            pd[name] = v[:nv]
        else:
            raise MeshError(f"field '{name}' has shape {v.shape}: expected {nv} vertices or {nc} cells",
                            source=mesh.source, fix="give vertex, P2-node or cell arrays")
    return pd, cd


def write_fields(path, mesh: TetMesh, fields: Mapping[str, np.ndarray]) -> Path:
    """Write the mesh with its facet markers and ``fields`` for ParaView (.vtu or .xdmf; see the module
    docstring); :func:`read_mesh` reads the mesh back."""
    path = Path(path)
    if _ext(path) == ".msh":
        raise MeshError("fields cannot be stored in .msh files", source=str(path),
                        fix="write fields to .vtu or .xdmf, and the bare mesh to .msh with write_mesh")
    pd, cd = _split_fields(mesh, fields)
    return write_mesh(path, mesh, point_data=pd, cell_data=cd)


def write_time_series(path, mesh: TetMesh, steps: Sequence[tuple[float, Mapping[str, np.ndarray]]]) -> Path:
    """Write an XDMF time series (``path`` .xdmf + its .h5) of fields on the tetrahedra for ParaView: one
    ``(time, fields)`` per step, fields as in :func:`write_fields`."""
    import meshio

    path = Path(path)
    if path.suffix.lower() not in (".xdmf", ".xmf"):
        raise MeshError("a time series is written as XDMF", source=str(path), fix="use a .xdmf file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    # meshio puts the .h5 next to the working directory, and names it so in the XML: write from the folder
    with contextlib.chdir(path.parent), meshio.xdmf.TimeSeriesWriter(path.name) as writer:
        writer.write_points_cells(mesh.points, [("tetra", mesh.cells)])
        for t, fields in steps:
            pd, cd = _split_fields(mesh, fields)
            writer.write_data(float(t), point_data=pd, cell_data={k: [np.asarray(v)] for k, v in cd.items()})
    return path


__all__ = ["read_mesh", "write_mesh", "write_fields", "write_time_series"]
