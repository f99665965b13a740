"""The tetrahedral mesh: vertices, cells, marked boundary facets.

A :class:`TetMesh` is plain arrays (scikit-fem style): ``points`` (nv, 3) in mm, ``cells`` (nc, 4) with
positive orientation, and marked boundary facets ``facets`` (nf, 3) whose vertex order gives the outward
normal, ``facet_markers`` (nf,) integer tags, and ``facet_names`` mapping names (e.g. ``"endo"``) to tags.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import MeshError

#: the 4 faces of a tetrahedron, each opposite the vertex with the same index, ordered so that the
#: right-hand normal points out of a positively oriented cell
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


@dataclass
class TetMesh:
    points: np.ndarray
    cells: np.ndarray
    facets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))
    facet_markers: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    facet_names: dict[str, int] = field(default_factory=dict)
    cell_markers: np.ndarray | None = None
    cell_names: dict[str, int] = field(default_factory=dict)
    source: str | None = None

    def __post_init__(self):
        self.points = np.ascontiguousarray(self.points, dtype=float)
        self.cells = np.ascontiguousarray(self.cells, dtype=np.int64)
        self.facets = np.ascontiguousarray(self.facets, dtype=np.int64).reshape(-1, 3)
        self.facet_markers = np.ascontiguousarray(self.facet_markers, dtype=np.int64).reshape(-1)
        if self.cell_markers is not None:
            self.cell_markers = np.ascontiguousarray(self.cell_markers, dtype=np.int64)

    # ------------------------------------------------------------------ sizes and geometry
    @property
    def n_vertices(self) -> int:
        return self.points.shape[0]

    @property
    def n_cells(self) -> int:
        return self.cells.shape[0]

    def cell_volumes(self) -> np.ndarray:
        """Signed volumes (positive for correctly oriented cells), shape (nc,)."""
        p = self.points[self.cells]
        d = p[:, 1:, :] - p[:, :1, :]
        return np.einsum("ij,ij->i", d[:, 0], np.cross(d[:, 1], d[:, 2])) / 6.0

    def volume(self) -> float:
        return float(self.cell_volumes().sum())

    def hmax(self) -> float:
        """Largest edge length."""
        p = self.points[self.cells]
        pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
        return float(max(np.linalg.norm(p[:, i] - p[:, j], axis=1).max() for i, j in pairs))

    # ------------------------------------------------------------------ markers
    def marker_id(self, name_or_id: str | int) -> int:
        if isinstance(name_or_id, (int, np.integer)):
            return int(name_or_id)
        if name_or_id not in self.facet_names:
            known = ", ".join(sorted(self.facet_names)) or "none"
            raise MeshError(f"no facet marker named '{name_or_id}' (known: {known})",
                            source=self.source, fix="tag the boundary facets or pass the right marker name")
        return self.facet_names[name_or_id]

    def facets_of(self, marker: str | int) -> np.ndarray:
        """Indices into ``facets`` carrying ``marker`` (name or integer tag)."""
        ids = np.flatnonzero(self.facet_markers == self.marker_id(marker))
        if ids.size == 0:
            raise MeshError(f"facet marker '{marker}' tags no facet", source=self.source,
                            fix="check the mesh's facet markers")
        return ids

    def vertices_of(self, marker: str | int) -> np.ndarray:
        return np.unique(self.facets[self.facets_of(marker)])

    # ------------------------------------------------------------------ topology
    def boundary_facets(self) -> np.ndarray:
        """All boundary faces (nb, 3) with outward orientation, found from the cells."""
        faces = self.cells[:, TET_FACES].reshape(-1, 3)
        key = np.sort(faces, axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return faces[counts[inv.reshape(-1)] == 1]

    def facet_cells(self) -> np.ndarray:
        """Index of the cell each marked facet bounds, shape (nf,); -1 for a facet of no cell."""
        if self.facets.size == 0:
            return np.zeros(0, dtype=np.int64)
        faces = np.sort(self.cells[:, TET_FACES].reshape(-1, 3), axis=1)
        keys = np.vstack([faces, np.sort(self.facets, axis=1)])
        _, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        owner = np.full(inv.max() + 1, -1, dtype=np.int64)
        owner[inv[: len(faces)]] = np.arange(len(faces)) // 4
        return owner[inv[len(faces):]]

    def orient_facets(self) -> None:
        """Reorder each marked facet so its right-hand normal points out of its cell."""
        if self.facets.size == 0:
            return
        bnd = self.boundary_facets()
        lookup = {tuple(sorted(f)): f for f in map(tuple, bnd)}
        out = np.empty_like(self.facets)
        for k, f in enumerate(map(tuple, self.facets)):
            g = lookup.get(tuple(sorted(f)))
            if g is None:
                raise MeshError(f"marked facet {list(f)} is not on the boundary", source=self.source,
                                fix="facet markers must tag boundary triangles only")
            out[k] = g
        self.facets = out

    def validate(self, *, min_quality: float = 1e-8) -> "TetMesh":
        """Raise :class:`MeshError` for NaN coordinates, bad indices, inverted or degenerate cells."""
        src = self.source
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise MeshError("points must be an (n, 3) array", source=src, fix="provide 3-D coordinates")
        if self.cells.ndim != 2 or self.cells.shape[1] != 4:
            raise MeshError("mesh is not tetrahedral (cells need 4 vertices)", source=src,
                            fix="export a tetrahedral (tetra) mesh")
        if self.n_cells == 0:
            raise MeshError("mesh has no tetrahedra", source=src, fix="export the volume cells")
        if not np.all(np.isfinite(self.points)):
            raise MeshError("mesh coordinates contain NaN or inf", source=src, fix="repair the mesh file")
        if self.cells.min() < 0 or self.cells.max() >= self.n_vertices:
            raise MeshError("cell vertex index out of range", source=src, fix="repair the mesh file")
        vol = self.cell_volumes()
        scale = max(self.hmax(), 1e-300) ** 3
        inverted = np.flatnonzero(vol < -min_quality * scale)
        if inverted.size:
            raise MeshError(f"{inverted.size} inverted tetrahedra (first: cell {inverted[0]}, volume "
                            f"{vol[inverted[0]]:.3g} mm^3)", source=src,
                            fix="re-mesh, or read it with fix_orientation=True to swap two vertices of each "
                                "inverted cell", remedy="fix_orientation")
        degenerate = np.flatnonzero(np.abs(vol) <= min_quality * scale)
        if degenerate.size:
            raise MeshError(f"{degenerate.size} degenerate (zero-volume) tetrahedra (first: cell "
                            f"{degenerate[0]})", source=src, fix="re-mesh to remove flat cells")
        if self.facets.size and (self.facets.min() < 0 or self.facets.max() >= self.n_vertices):
            raise MeshError("facet vertex index out of range", source=src, fix="repair the mesh file")
        if self.facet_markers.shape[0] != self.facets.shape[0]:
            raise MeshError("facet_markers and facets differ in length", source=src,
                            fix="give one marker per facet")
        return self

    def fix_orientation(self) -> "TetMesh":
        """Swap two vertices of negatively oriented cells (for meshes from other tools)."""
        neg = self.cell_volumes() < 0
        self.cells[neg] = self.cells[neg][:, [0, 2, 1, 3]]
        return self

    def copy(self) -> "TetMesh":
        return TetMesh(self.points.copy(), self.cells.copy(), self.facets.copy(), self.facet_markers.copy(),
                       dict(self.facet_names),
                       None if self.cell_markers is None else self.cell_markers.copy(), dict(self.cell_names),
                       self.source)

    def moved(self, displacement: np.ndarray) -> "TetMesh":
        """A copy with vertices moved by a (nv, 3) displacement (e.g. to draw the deformed state)."""
        m = self.copy()
        m.points = self.points + np.asarray(displacement)[: self.n_vertices]
        return m
