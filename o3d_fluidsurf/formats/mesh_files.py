"""Mesh files out: PLY, OBJ and binary STL ours; ASCII STL, OFF, glTF/GLB through Open3D; VTK/VTU through meshio.

Every file is verified before it is published (:mod:`o3d_fluidsurf.formats.atomic`): its
triangles are counted from the header (binary PLY and STL), from its lines (OBJ) or by
reading it back. Our writers take an :class:`~o3d_fluidsurf.structures.mesh.ArrayMesh`
without importing Open3D (about a second of start-up).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError, InputTypeError, MeshError
from o3d_fluidsurf.formats.atomic import write_atomic
from o3d_fluidsurf.formats.checks import check_written_mesh
from o3d_fluidsurf.formats.extensions import ATTRIBUTE_MESH_EXTENSIONS, MESH_EXTENSIONS
from o3d_fluidsurf.structures.mesh import ArrayMesh, triangle_normals

__all__ = ["ATTRIBUTE_MESH_EXTENSIONS", "MESH_EXTENSIONS", "write_mesh"]

# MESH_EXTENSIONS: the extensions write_mesh writes (Open3D's triangle-mesh writers, and
# meshio's legacy-VTK and VTU writers), kept in .extensions so the CLI starts fast.


# ATTRIBUTE_MESH_EXTENSIONS: the mesh formats that keep per-vertex attributes
# (write_mesh's ``attributes``). Open3D 0.20's writers drop every vertex attribute but
# normals and colours, also from a tensor mesh (it is converted to a legacy mesh
# first), so PLY with attributes is written by our own PLY writer, and VTK/VTU by meshio.


def write_mesh(
    mesh: Any,
    path: str | os.PathLike[str],
    *,
    write_ascii: bool = False,
    attributes: Mapping[str, Any] | None = None,
) -> Path:
    """Write a triangle mesh, atomically, optionally with per-vertex attributes.

    Formats (by extension):

    ========  ===========================  =========================================
    ext       writer                        kept besides vertices and triangles
    ========  ===========================  =========================================
    .ply      ours                          normals, colours, **attributes**
    .vtk      meshio, legacy VTK 4.2        normals, colours, **attributes**
    .vtu      meshio, VTK XML (zlib)        normals, colours, **attributes**
    .obj      ours (Open3D with colours)    normals, colours
    .off      Open3D                        colours
    .stl      ours (ASCII: Open3D)          face normals
    .gltf     Open3D                        normals, colours
    .glb      Open3D                        normals, colours
    ========  ===========================  =========================================

    PLY with attributes: binary little-endian (or ASCII) with vertex properties ``x y
    z`` (double), ``nx ny nz`` (double), ``red green blue`` (uchar), then each scalar
    attribute as one property and each k-vector as ``name_0 … name_{k-1}`` (the
    convention of Open3D's tensor PLY I/O: ``o3d.t.io.read_point_cloud`` and
    :func:`read_particle_data` read them back). Faces are ``list uchar int
    vertex_indices``. VTK/VTU keep each attribute as one point-data array (normals as
    ``normals``, colours in [0, 1] as ``colors``).

    Parameters
    ----------
    mesh : ArrayMesh, open3d.geometry.TriangleMesh or open3d.t.geometry.TriangleMesh
        Vertices ``(V, 3)``, triangles ``(T, 3)``. A tensor mesh's vertex attributes
        other than ``positions``, ``normals`` and ``colors`` are written as attributes.
        OBJ keeps every digit (``repr`` of each float64; Open3D's writer keeps 6).
    path : str or os.PathLike, ending in one of :data:`MESH_EXTENSIONS`.
    write_ascii : bool, text instead of binary where the format has both (PLY, STL, VTK, VTU).
    attributes : mapping name → ``(V,)`` or ``(V, k)`` array, or None
        Per-vertex values (float32/float64, integers that fit int32, bool, uint8);
        only for :data:`ATTRIBUTE_MESH_EXTENSIONS`. Names: non-empty, no whitespace,
        not a standard column (``x``, ``nx``, ``red``, ...).

    Returns
    -------
    path : Path, the file written.

    Raises
    ------
    InputError
        Unsupported extension; attributes for a format that cannot keep them; an
        attribute of the wrong length, dtype or name.
    InputTypeError
        ``mesh`` is not an Open3D triangle mesh.
    MeshError
        The writer refused the mesh (for example an empty mesh as PLY).
    OutputError
        The file could not be written completely (no space, quota, I/O error, a folder
        that is not writable); nothing is left at ``path`` but what was there before.
    OSError
        The directory does not exist.
    """
    target = Path(path)
    ext = target.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise InputError(
            f"{target}: unsupported mesh extension {target.suffix or '(none)'!r}; "
            f"supported: {', '.join(MESH_EXTENSIONS)}"
        )
    if attributes is not None and not isinstance(attributes, Mapping):
        raise InputTypeError(f"attributes must be a mapping name → array, got {type(attributes).__name__}")
    extra: dict[str, Any] = dict(attributes or {})
    if not isinstance(mesh, ArrayMesh):
        mesh = _legacy_mesh(mesh, extra)
    n_vertices = len(mesh.vertices)
    checked = {name: _mesh_attribute(name, value, n_vertices, target) for name, value in extra.items()}
    if checked and ext not in ATTRIBUTE_MESH_EXTENSIONS:
        raise InputError(
            f"{target}: {ext} keeps no per-vertex attributes (asked for {', '.join(checked)}); "
            f"use one of {', '.join(ATTRIBUTE_MESH_EXTENSIONS)}"
        )
    n_triangles = len(mesh.triangles)
    # what a binary PLY of it takes: positions and normals as doubles, colours, faces
    expected = n_vertices * (48 + 3 + 8 * len(checked)) + 13 * n_triangles + 1024

    def verify(tmp: Path) -> str | None:  # C++ writers report no short write: count what is there
        return check_written_mesh(tmp, n_triangles)

    def save(writer: Callable[[str], None]) -> Path:
        return write_atomic(target, writer, verify=verify, expected_bytes=expected)

    if ext in (".vtk", ".vtu"):
        return save(lambda tmp: _write_meshio(tmp, mesh, checked, ext, write_ascii))
    if ext == ".ply":
        if n_vertices == 0 or n_triangles == 0:
            raise MeshError(
                f"{target}: could not write the mesh ({n_vertices} vertices, {n_triangles} triangles) as .ply: "
                "a PLY mesh needs triangles"
            )
        # ours, not Open3D's: a short write raises here (Open3D's prints a line per
        # failed vertex and returns success), and it does not need open3d's writer
        return save(lambda tmp: _write_ply(tmp, mesh, checked, write_ascii))
    plain = isinstance(mesh, ArrayMesh) or not (mesh.has_vertex_colors() or mesh.has_triangle_uvs())
    if ext == ".obj" and plain and n_triangles > 0:  # colours or textures: Open3D's writer keeps them
        return save(lambda tmp: _write_obj(tmp, mesh))
    if ext == ".stl" and not write_ascii and n_triangles > 0:
        return save(lambda tmp: _write_stl(tmp, mesh))
    import open3d as o3d

    if isinstance(mesh, ArrayMesh):
        mesh = mesh.to_open3d()
    if ext == ".stl" and not mesh.has_triangle_normals():
        mesh = o3d.geometry.TriangleMesh(mesh)  # Open3D's STL writer needs face normals; leave the caller's mesh alone
        mesh.compute_triangle_normals()

    def _write(tmp: str) -> None:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            ok = o3d.io.write_triangle_mesh(tmp, mesh, write_ascii=write_ascii)  # type: ignore[arg-type]
        if not ok:
            raise MeshError(
                f"{target}: Open3D could not write the mesh ({len(mesh.vertices)} vertices, "
                f"{len(mesh.triangles)} triangles) as {ext}"
            )

    return save(_write)


def _legacy_mesh(mesh: Any, extra: dict[str, Any]) -> Any:
    """An Open3D mesh as a legacy ``TriangleMesh``; a tensor mesh's own vertex attributes
    go into ``extra``."""
    import open3d as o3d

    if isinstance(mesh, o3d.t.geometry.TriangleMesh):
        for key in mesh.vertex:
            if key in ("positions", "normals", "colors"):
                continue
            if key in extra:
                raise InputError(
                    f"attribute {key!r} is given both as an argument and as a vertex attribute of the mesh"
                )
            extra[key] = mesh.vertex[key].cpu().numpy()
        mesh = mesh.to_legacy()
    if not isinstance(mesh, o3d.geometry.TriangleMesh):
        raise InputTypeError(f"mesh must be an open3d TriangleMesh or an ArrayMesh, got {type(mesh).__name__}")
    return mesh


def _write_obj(tmp: str, mesh: Any) -> None:
    """Wavefront OBJ: ``v x y z`` (every digit: ``repr`` of the float64), ``vn`` when the
    mesh has vertex normals, then ``f a b c`` (``f a//a b//b c//c`` with normals), 1-based."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    tris = np.asarray(mesh.triangles, dtype=np.int64) + 1
    normals = mesh.has_vertex_normals()
    head = f"# Created by o3d_fluidsurf\n# number of vertices: {len(v)}\n# number of triangles: {len(tris)}\n"
    with open(tmp, "w", encoding="ascii", newline="\n") as fh:
        fh.write(head)
        fh.write(("v %r %r %r\n" * len(v)) % tuple(v.ravel().tolist()))
        if normals:
            nrm = np.asarray(mesh.vertex_normals, dtype=np.float64)
            fh.write(("vn %r %r %r\n" * len(nrm)) % tuple(nrm.ravel().tolist()))
            fh.write(("f %d//%d %d//%d %d//%d\n" * len(tris)) % tuple(np.repeat(tris.ravel(), 2).tolist()))
        else:
            fh.write(("f %d %d %d\n" * len(tris)) % tuple(tris.ravel().tolist()))


def _write_stl(tmp: str, mesh: Any) -> None:
    """Binary STL: 80-byte header, a uint32 count, per triangle its unit normal and three
    corners (float32) and a zero uint16. Normals: the mesh's own triangle normals, else
    Open3D's ``compute_triangle_normals`` (the normalised ``(v1 − v0) × (v2 − v0)``)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int64)
    if mesh.has_triangle_normals():
        n = np.asarray(mesh.triangle_normals, dtype=np.float64)
    else:
        n = triangle_normals(v, f)
    rec = np.zeros(len(f), dtype=np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")]))
    rec["n"] = n
    rec["v"] = v[f]
    with open(tmp, "wb") as fh:
        fh.write(b"Created by o3d_fluidsurf".ljust(80, b"\0"))
        fh.write(np.uint32(len(f)).astype("<u4").tobytes())
        fh.write(rec.tobytes())


# Vertex columns of our PLY writer that attribute names must not shadow.
_PLY_RESERVED = {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha"}


# numpy dtype → PLY property type.
_PLY_TYPES = {"f4": "float", "f8": "double", "i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
              "i4": "int", "u4": "uint"}  # fmt: skip


def _mesh_attribute(name: Any, value: Any, n_vertices: int, target: Path) -> np.ndarray:
    """A per-vertex attribute as a ``(V,)`` or ``(V, k)`` array of a PLY/VTK-storable dtype."""
    if not isinstance(name, str) or not name or any(ch.isspace() for ch in name):
        raise InputError(f"{target}: attribute names must be non-empty and without whitespace, got {name!r}")
    if name in _PLY_RESERVED or name in ("normals", "colors"):
        raise InputError(f"{target}: attribute name {name!r} is reserved for the mesh's own columns; rename it")
    arr = np.asarray(value)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim not in (1, 2) or arr.shape[0] != n_vertices or (arr.ndim == 2 and arr.shape[1] == 0):
        raise InputError(
            f"{target}: attribute {name!r} must have shape ({n_vertices},) or ({n_vertices}, k), got {arr.shape}"
        )
    kind = arr.dtype.kind
    if kind == "b":
        arr = arr.astype(np.uint8)
    elif kind in "iu" and arr.dtype.itemsize == 8:
        info = np.iinfo(np.int32)
        if arr.size and (int(arr.min()) < info.min or int(arr.max()) > info.max):
            raise InputError(f"{target}: attribute {name!r} has integers beyond 32 bits, which PLY/VTK cannot store")
        arr = arr.astype(np.int32)
    elif kind == "f" and arr.dtype.itemsize not in (4, 8):
        # PLY and VTK store 32- and 64-bit floats only (float16, longdouble)
        arr = arr.astype(np.float32 if arr.dtype.itemsize < 4 else np.float64)
    elif kind not in "fiu":
        raise InputError(f"{target}: attribute {name!r} has dtype {arr.dtype}; need floats, integers or booleans")
    return np.ascontiguousarray(arr.astype(arr.dtype.newbyteorder("=")))


def _columns(mesh: Any, attributes: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
    """The PLY vertex columns ``(name, (V,) array)`` in order."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    cols = [("x", v[:, 0]), ("y", v[:, 1]), ("z", v[:, 2])]
    if mesh.has_vertex_normals():
        nrm = np.asarray(mesh.vertex_normals, dtype=np.float64)
        cols += [("nx", nrm[:, 0]), ("ny", nrm[:, 1]), ("nz", nrm[:, 2])]
    if mesh.has_vertex_colors():
        # Open3D's own PLY writer rounds the same way.
        rgb = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
        cols += [("red", rgb[:, 0]), ("green", rgb[:, 1]), ("blue", rgb[:, 2])]
    for name, arr in attributes.items():
        if arr.ndim == 1:
            cols.append((name, arr))
        else:
            cols += [(f"{name}_{c}", arr[:, c]) for c in range(arr.shape[1])]
    names = [n for n, _ in cols]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"attribute columns collide: {', '.join(dup)} (a vector's name_<i> clashes with another name)")
    return cols


def _write_ply(tmp: str, mesh: Any, attributes: dict[str, np.ndarray], write_ascii: bool) -> None:
    cols = _columns(mesh, attributes)
    tris = np.asarray(mesh.triangles, dtype=np.int64)
    n_v, n_t = cols[0][1].shape[0], tris.shape[0]
    header = [
        "ply",
        f"format {'ascii' if write_ascii else 'binary_little_endian'} 1.0",
        "comment Created by o3d_fluidsurf",
    ]
    header.append(f"element vertex {n_v}")
    header += [f"property {_PLY_TYPES[a.dtype.str[1:]]} {name}" for name, a in cols]
    header += [f"element face {n_t}", "property list uchar int vertex_indices", "end_header"]
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        if write_ascii:
            import io as _io

            fmts = ["%.17g" if a.dtype.kind == "f" and a.dtype.itemsize == 8 else "%.9g" if a.dtype.kind == "f" else "%d"
                    for _, a in cols]  # fmt: skip  # round-trip precision per type
            table = np.empty((n_v, len(cols)), dtype=object)
            for c, (_, a) in enumerate(cols):
                table[:, c] = a
            buf = _io.StringIO()
            np.savetxt(buf, table, fmt=fmts, delimiter=" ")
            faces = np.hstack([np.full((n_t, 1), 3, np.int64), tris])
            np.savetxt(buf, faces, fmt="%d", delimiter=" ")
            fh.write(buf.getvalue().encode("ascii"))
        else:
            vdt = np.dtype([(name, a.dtype.newbyteorder("<")) for name, a in cols])
            vert = np.empty(n_v, dtype=vdt)
            for name, a in cols:
                vert[name] = a
            fh.write(vert.tobytes())
            face = np.empty(n_t, dtype=np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
            face["n"] = 3
            face["v"] = tris
            fh.write(face.tobytes())


def _write_meshio(tmp: str, mesh: Any, attributes: dict[str, np.ndarray], ext: str, write_ascii: bool) -> None:
    import meshio
    from meshio import vtk as vtk_format
    from meshio import vtu as vtu_format

    point_data: dict[str, np.ndarray] = {}
    if mesh.has_vertex_normals():
        point_data["normals"] = np.asarray(mesh.vertex_normals, dtype=np.float64)
    if mesh.has_vertex_colors():
        point_data["colors"] = np.asarray(mesh.vertex_colors, dtype=np.float64)
    point_data.update(attributes)
    out = meshio.Mesh(
        np.asarray(mesh.vertices, dtype=np.float64),
        [("triangle", np.asarray(mesh.triangles, dtype=np.int64))],
        point_data=point_data,
    )
    if ext == ".vtk":
        # 4.2, not meshio's default 5.1: splashsurf (vtkio) and older ParaView read only 4.2.
        vtk_format.write(tmp, out, fmt_version="4.2", binary=not write_ascii)
    else:
        vtu_format.write(tmp, out, binary=not write_ascii, compression="zlib" if not write_ascii else None)
