"""A triangle mesh as numpy arrays: what the command line meshes and writes without importing Open3D.

:class:`ArrayMesh` has the parts of ``open3d.geometry.TriangleMesh`` that the writers
read (``vertices``, ``triangles``, ``vertex_normals``, ``has_vertex_normals()``, ...),
so :func:`o3d_fluidsurf.formats.mesh_files.write_mesh` takes either. Importing Open3D
costs about a second (0.5 s of it its plotting dependencies), so the command line keeps
to arrays unless an Open3D operation (decimation, mesh smoothing, the vertex-manifold
check) is asked for; :meth:`ArrayMesh.to_open3d` and :meth:`ArrayMesh.from_open3d`
convert.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import open3d as o3d

__all__ = ["ArrayMesh", "triangle_normals", "vertex_normals"]


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals, bit for bit what Open3D's ``compute_vertex_normals`` gives.

    Each vertex sums the cross products ``(v1 − v0) × (v2 − v0)`` of its triangles in
    triangle order, then is divided by its length (Eigen's ``normalize``: a zero sum
    stays zero). ``tests/test_formats.py`` compares it with Open3D's.

    Parameters
    ----------
    vertices : (V, 3) float64.
    triangles : (T, 3) integer, vertex indices.

    Returns
    -------
    normals : (V, 3) float64.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    n = np.zeros((v.shape[0], 3), dtype=np.float64)
    if f.shape[0] == 0:
        return n
    face = _cross(v, f)
    corners = f.reshape(-1)  # t0c0, t0c1, t0c2, t1c0, ...: the order Open3D adds them in
    for c in range(3):
        n[:, c] = np.bincount(corners, weights=np.repeat(face[:, c], 3), minlength=v.shape[0])
    return _normalised(n)


def triangle_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit triangle normals, as Open3D's ``compute_triangle_normals``: the normalised
    ``(v1 − v0) × (v2 − v0)`` (a degenerate triangle's stays zero).

    vertices : (V, 3) float64; triangles : (T, 3) integer. Returns (T, 3) float64.
    """
    return _normalised(_cross(np.asarray(vertices, dtype=np.float64), np.asarray(triangles, dtype=np.int64)))


def _cross(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def _normalised(n: np.ndarray) -> np.ndarray:
    """Rows of ``n`` divided by their length in place (Eigen's ``normalize``: zero stays zero)."""
    length = np.sqrt((n * n).sum(axis=1))
    nonzero = length > 0
    n[nonzero] /= length[nonzero, None]
    return n


class ArrayMesh:
    """A triangle mesh of numpy arrays, read like an ``open3d.geometry.TriangleMesh``.

    Attributes
    ----------
    vertices : (V, 3) float64, world coordinates.
    triangles : (T, 3) int32, vertex indices, counter-clockwise seen from outside.
    vertex_normals : (V, 3) float64 unit normals, or an empty (0, 3) array for none.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    vertex_normals: np.ndarray

    def __repr__(self) -> str:
        normals = ", normals" if self.has_vertex_normals() else ""
        return f"ArrayMesh({len(self.vertices):,} vertices, {len(self.triangles):,} triangles{normals})"

    def __init__(self, vertices: Any, triangles: Any, vertex_normals: Any = None) -> None:
        self.vertices = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64).reshape(-1, 3))
        self.triangles = np.ascontiguousarray(np.asarray(triangles, dtype=np.int32).reshape(-1, 3))
        normals = np.zeros((0, 3)) if vertex_normals is None else vertex_normals
        self.vertex_normals = np.ascontiguousarray(np.asarray(normals, dtype=np.float64).reshape(-1, 3))

    @property
    def vertex_colors(self) -> np.ndarray:
        """(0, 3) float64: an array mesh has no colours."""
        return np.zeros((0, 3), dtype=np.float64)

    def has_vertex_normals(self) -> bool:
        return self.vertex_normals.shape[0] > 0 and self.vertex_normals.shape[0] == self.vertices.shape[0]

    def has_vertex_colors(self) -> bool:
        return False

    def has_triangle_normals(self) -> bool:
        return False

    def compute_vertex_normals(self) -> "ArrayMesh":
        """Set :attr:`vertex_normals` to :func:`vertex_normals` (Open3D's); returns self."""
        self.vertex_normals = vertex_normals(self.vertices, self.triangles)
        return self

    def to_open3d(self) -> "o3d.geometry.TriangleMesh":
        """The same mesh as an ``open3d.geometry.TriangleMesh`` (imports Open3D)."""
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh()
        if self.triangles.shape[0] == 0:
            return mesh
        mesh.vertices = o3d.utility.Vector3dVector(self.vertices)
        mesh.triangles = o3d.utility.Vector3iVector(self.triangles)
        if self.has_vertex_normals():
            mesh.vertex_normals = o3d.utility.Vector3dVector(self.vertex_normals)
        return mesh

    @classmethod
    def from_open3d(cls, mesh: Any) -> "ArrayMesh":
        """An ``open3d.geometry.TriangleMesh``'s vertices, triangles and vertex normals (colours are dropped)."""
        normals = np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.triangles), normals)
