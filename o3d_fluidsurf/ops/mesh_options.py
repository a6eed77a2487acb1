"""What to do to a mesh after marching cubes: level, decimation, smoothing, a box cut, normals, checks.

:class:`MeshOptions` gathers the options splashsurf users look for (``--mesh-aabb-min/max``,
``--normals``, smoothing, decimation, ``--check-mesh``); :func:`apply_mesh_options` runs
them on a mesh of a level set, in this order:

0. with ``smooth_method="field"`` (the default), ``smooth_iters`` iterations of
   volume-preserving mean-curvature flow of φ on the band
   (:func:`o3d_fluidsurf.ops.smoothing.smooth_level_set`, :func:`prepare_level_set`):
   the mesh of a smoothed field cannot fold;
1. marching cubes of the ``iso`` level (:func:`o3d_fluidsurf.ops.meshing.extract_mesh`);
2. quadric decimation to ``decimate`` triangles (Open3D's ``simplify_quadric_decimation``);
3. with ``smooth_method="taubin"``, ``smooth_iters`` iterations of Taubin smoothing
   (λ = 0.5, μ = −0.53, Open3D's ``filter_smooth_taubin``; it can fold thin sheets), with
   ``"laplacian"`` the guarded Laplacian filter
   (:func:`o3d_fluidsurf.ops.smoothing.smooth_mesh_laplacian`); the volume change is reported;
4. the cut to ``aabb``: triangles outside the box go, triangles crossing its planes are
   clipped against them (new vertices on the planes, shared by neighbouring triangles),
   as splashsurf does. **The mesh is then open at the cut** (its boundary lies on the
   box's faces);
5. vertex normals: ``∇φ/|∇φ|`` of the level set at the final vertices with
   ``normals=True`` (:meth:`o3d_fluidsurf.structures.level_set.LevelSet.normals`),
   else Open3D's area-weighted face averages;
6. with ``check=True``, :func:`check_mesh`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, TypeVar, get_args

import numpy as np

from o3d_fluidsurf._types import SmoothMethod
from o3d_fluidsurf.errors import InputError, InputTypeError, MeshError
from o3d_fluidsurf.kernels.memory import small_pages
from o3d_fluidsurf.ops.mesh_clip import clip_to_aabb
from o3d_fluidsurf.ops.meshing import extract_mesh_arrays
from o3d_fluidsurf.params import check_aabb
from o3d_fluidsurf.structures.level_set import LevelSet
from o3d_fluidsurf.structures.mesh import ArrayMesh

if TYPE_CHECKING:  # pragma: no cover
    import open3d as o3d

__all__ = [
    "mesh_level_set",
    "mesh_level_set_arrays",
    "apply_mesh_options_arrays",
    "MeshOptions",
    "MeshCheck",
    "apply_mesh_options",
    "check_mesh",
    "clip_to_aabb",
    "describe_report",
    "mesh_volume",
    "prepare_level_set",
    "SMOOTH_METHODS",
]

#: The choices of ``MeshOptions.smooth_method`` (CLI ``--smooth``).
SMOOTH_METHODS: tuple[str, ...] = get_args(SmoothMethod)
_L = TypeVar("_L", bound=LevelSet)

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class MeshOptions:
    """Options of :meth:`o3d_fluidsurf.FluidSurface.to_mesh` (and the CLI's mesh options).

    Attributes
    ----------
    iso : float, world units (default 0)
        The level of φ to mesh: positive values inflate the surface, negative ones
        deflate it. Must lie strictly inside the band ``(-band, band)``. CLI ``--iso``.
    aabb : ((x, y, z), (x, y, z)) or None, world units
        Keep only the part of the mesh inside this box (lower, upper corner); crossing
        triangles are clipped at the box's planes, so the mesh is open there. CLI
        ``--mesh-aabb-min/--mesh-aabb-max``.
    normals : bool
        Vertex normals from the SDF's gradient ``∇φ/|∇φ|`` (central differences,
        trilinearly interpolated) instead of Open3D's face averages. Written into
        PLY, OBJ, VTK and VTU files. CLI ``--normals``.
    smooth_iters : int, count (default 0)
        Iterations of smoothing (``smooth_method``). CLI ``--smooth-iters``.
    smooth_method : "field" (default), "taubin" or "laplacian"
        ``"field"``: volume-preserving mean-curvature flow of φ on the band before
        marching cubes — never folds the mesh (0 self-intersections on the real frames
        and a one-cell sheet, docs/results.md); ``"taubin"``: Open3D's Taubin filter on
        the mesh (λ 0.5, μ −0.53; folds thin sheets); ``"laplacian"``: a Laplacian mesh
        filter with a step guard. CLI ``--smooth``.
    decimate : int or None, count of triangles
        Quadric-error decimation to at most this many triangles (none if the mesh
        has fewer already). CLI ``--decimate``.
    check : bool
        Run :func:`check_mesh` on the result (closed, manifold, oriented, self-
        intersections). CLI ``--check-mesh``.
    """

    iso: float = 0.0
    aabb: Box | None = None
    normals: bool = False
    smooth_iters: int = 0
    decimate: int | None = None
    check: bool = False
    smooth_method: SmoothMethod = "field"

    def __post_init__(self) -> None:
        if isinstance(self.iso, bool) or not isinstance(self.iso, (int, float, np.integer, np.floating)):
            raise InputTypeError(f"MeshOptions.iso must be a real number (world units), got {self.iso!r}")
        if not math.isfinite(float(self.iso)):
            raise InputError(f"MeshOptions.iso must be finite, got {self.iso!r}")
        object.__setattr__(self, "iso", float(self.iso))
        if self.aabb is not None:
            if isinstance(self.aabb, (str, bytes)) or len(self.aabb) != 2:
                raise InputError(
                    f"MeshOptions.aabb must be (lower (x, y, z), upper (x, y, z)) or None, got {self.aabb!r}"
                )
            object.__setattr__(self, "aabb", check_aabb(*self.aabb, name="MeshOptions.aabb"))
        for name in ("normals", "check"):
            if not isinstance(getattr(self, name), bool):
                raise InputTypeError(f"MeshOptions.{name} must be a bool, got {getattr(self, name)!r}")
        it = self.smooth_iters
        if isinstance(it, bool) or not isinstance(it, (int, np.integer)) or it < 0:
            raise InputError(f"MeshOptions.smooth_iters must be an integer >= 0, got {it!r}")
        object.__setattr__(self, "smooth_iters", int(it))
        if not isinstance(self.smooth_method, str) or self.smooth_method not in SMOOTH_METHODS:
            raise InputError(
                f"MeshOptions.smooth_method must be one of {', '.join(SMOOTH_METHODS)}, got {self.smooth_method!r}"
            )
        d = self.decimate
        if d is not None:
            if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 1:
                raise InputError(f"MeshOptions.decimate must be a positive number of triangles or None, got {d!r}")
            object.__setattr__(self, "decimate", int(d))

    @property
    def is_default(self) -> bool:
        """Whether these options give the plain marching-cubes mesh."""
        return self == MeshOptions()


@dataclass(frozen=True)
class MeshCheck:
    """What :func:`check_mesh` found.

    Attributes
    ----------
    closed : bool, no boundary edge (every edge has two triangles: watertight).
    edge_manifold : bool, no edge with more than two triangles.
    vertex_manifold : bool, the triangles around every vertex form one fan.
    oriented : bool, every interior edge is used once in each direction (consistent
        winding).
    self_intersecting_faces : int, triangles that intersect a non-adjacent one
        (MeshLab's per-face test).
    boundary_edges, nonmanifold_edges : int, counts behind ``closed`` / ``edge_manifold``.
    """

    closed: bool
    edge_manifold: bool
    vertex_manifold: bool
    oriented: bool
    self_intersecting_faces: int
    boundary_edges: int = 0
    nonmanifold_edges: int = 0
    triangles: int = 0

    @property
    def ok(self) -> bool:
        """Closed, manifold, consistently oriented and free of self-intersections."""
        return (
            self.closed
            and self.edge_manifold
            and self.vertex_manifold
            and self.oriented
            and self.self_intersecting_faces == 0
        )

    def line(self) -> str:
        """One line of results, e.g. ``mesh check: OK (closed, edge-manifold, ...)``."""

        def yes(flag: bool, word: str, extra: str = "") -> str:
            return word if flag else f"NOT {word}{extra}"

        parts = [
            yes(self.closed, "closed", f" ({self.boundary_edges:,} boundary edges)"),
            yes(self.edge_manifold, "edge-manifold", f" ({self.nonmanifold_edges:,} edges with > 2 triangles)"),
            yes(self.vertex_manifold, "vertex-manifold"),
            yes(self.oriented, "consistently oriented"),
            "no self-intersections"
            if self.self_intersecting_faces == 0
            else f"{self.self_intersecting_faces:,} self-intersecting triangles",
        ]
        return f"mesh check: {'OK' if self.ok else 'FAILED'} ({', '.join(parts)}; {self.triangles:,} triangles)"


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by a triangle mesh (divergence theorem; exact for closed meshes)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.shape[0] == 0:
        return 0.0
    c = v.mean(axis=0)  # about the centroid: less cancellation far from the origin
    a, b, d = v[f[:, 0]] - c, v[f[:, 1]] - c, v[f[:, 2]] - c
    return float(np.einsum("ij,ij->i", a, np.cross(b, d)).sum() / 6.0)


def _edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directed edges ``(3F, 2)`` of the triangles and their undirected keys ``(3F,)``."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    lo, hi = e.min(axis=1), e.max(axis=1)
    return e, (lo << 32) | hi


def check_mesh(mesh: "o3d.geometry.TriangleMesh | ArrayMesh") -> MeshCheck:
    """Check a mesh: closed, edge- and vertex-manifold, consistently oriented, self-intersections.

    The edge checks are exact counts over the triangles; the vertex check is Open3D's
    ``is_vertex_manifold``; self-intersections are MeshLab's
    ``compute_selection_by_self_intersections_per_face`` (a spatial grid, so fast on
    large meshes; Open3D's ``is_self_intersecting`` compares every pair).
    """
    import open3d as o3d

    if isinstance(mesh, ArrayMesh):
        mesh = mesh.to_open3d()
    if not isinstance(mesh, o3d.geometry.TriangleMesh):
        raise InputTypeError(f"mesh must be an open3d TriangleMesh, got {type(mesh).__name__}")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int64)
    if f.shape[0] == 0:
        return MeshCheck(False, True, True, True, 0, 0, 0, 0)
    directed, key = _edges(f)
    _u, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    boundary = int((counts == 1).sum())
    nonmanifold = int((counts > 2).sum())
    # consistent winding: an edge shared by two triangles appears once as (a, b), once as (b, a)
    forward = (directed[:, 0] < directed[:, 1]).astype(np.int64)
    n_forward = np.bincount(inverse.reshape(-1), weights=forward, minlength=len(counts))
    pair = counts == 2
    oriented = bool(np.all(n_forward[pair] == 1))
    vertex_manifold = bool(mesh.is_vertex_manifold())
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    crossing = int(ms.current_mesh().selected_face_number())
    return MeshCheck(
        closed=boundary == 0,
        edge_manifold=nonmanifold == 0,
        vertex_manifold=vertex_manifold,
        oriented=oriented,
        self_intersecting_faces=crossing,
        boundary_edges=boundary,
        nonmanifold_edges=nonmanifold,
        triangles=int(f.shape[0]),
    )


def apply_mesh_options(
    mesh: "o3d.geometry.TriangleMesh", surface: LevelSet, options: MeshOptions, report: dict[str, Any] | None = None
) -> "o3d.geometry.TriangleMesh":
    """Steps 2–6 of the module docstring on a marching-cubes ``mesh`` of ``surface``.

    Parameters
    ----------
    mesh : open3d.geometry.TriangleMesh, the (clean) marching-cubes mesh; not modified.
    surface : the level set it came from (for ∇φ normals).
    options : MeshOptions.
    report : dict or None; if given, gets ``triangles_marching_cubes``,
        ``triangles`` (final), and where they ran ``decimated_to``,
        ``smooth_volume_change`` (relative: (after − before) / before),
        ``aabb_triangles_removed`` and ``check`` (a :class:`MeshCheck`).

    Raises
    ------
    MeshError
        The box removes every triangle, or decimation/smoothing left none.
    """
    return apply_mesh_options_arrays(ArrayMesh.from_open3d(mesh), surface, options, report).to_open3d()


def apply_mesh_options_arrays(
    mesh: ArrayMesh, surface: LevelSet, options: MeshOptions, report: dict[str, Any] | None = None
) -> ArrayMesh:
    """:func:`apply_mesh_options` on an :class:`ArrayMesh`; Open3D is imported only for
    decimation, Taubin / Laplacian mesh smoothing and ``check``. ``mesh`` is not modified."""
    if not isinstance(options, MeshOptions):
        raise InputTypeError(f"options must be a MeshOptions, got {type(options).__name__}")
    rep: dict[str, Any] = {} if report is None else report
    out = ArrayMesh(mesh.vertices.copy(), mesh.triangles.copy(), mesh.vertex_normals.copy())
    rep["triangles_marching_cubes"] = len(out.triangles)
    if len(out.triangles) == 0:
        if options.aabb is not None:
            raise MeshError("the mesh is empty (no surface crossing the iso level), so --mesh-aabb keeps nothing")
        rep["triangles"] = 0
        if options.check:
            rep["check"] = check_mesh(out)
        return out
    if options.decimate is not None and len(out.triangles) > options.decimate:
        o3d_mesh = out.to_open3d().simplify_quadric_decimation(target_number_of_triangles=options.decimate)
        o3d_mesh.remove_unreferenced_vertices()
        out = ArrayMesh.from_open3d(o3d_mesh)
        rep["decimated_to"] = len(out.triangles)
    if options.smooth_iters > 0:
        rep["smooth_method"], rep["smooth_iters"] = options.smooth_method, options.smooth_iters
    if options.smooth_iters > 0 and options.smooth_method != "field":
        before = mesh_volume(out.vertices, out.triangles)
        if options.smooth_method == "taubin":
            smoothed = out.to_open3d().filter_smooth_taubin(
                number_of_iterations=options.smooth_iters, lambda_filter=0.5, mu=-0.53
            )
        else:
            from o3d_fluidsurf.ops.smoothing import smooth_mesh_laplacian

            smoothed, lap = smooth_mesh_laplacian(out.to_open3d(), options.smooth_iters, surface)
            rep["smooth_rejected_moves"] = lap["rejected_moves"]
        out = ArrayMesh.from_open3d(smoothed)
        after = mesh_volume(out.vertices, out.triangles)
        rep["smooth_volume_change"] = (after - before) / before if before else 0.0
    if options.aabb is not None:
        n0 = len(out.triangles)
        v, fc = clip_to_aabb(out.vertices, out.triangles, *options.aabb)
        if fc.shape[0] == 0:
            lo, hi = options.aabb
            raise MeshError(f"mesh_aabb {lo} – {hi} removes every triangle of the mesh (no surface inside the box)")
        out = ArrayMesh(v, fc)
        rep["aabb_triangles_removed"] = max(0, n0 - int(fc.shape[0]))
    if options.normals:
        out.vertex_normals = np.ascontiguousarray(surface.normals(out.vertices), dtype=np.float64)
    else:
        out.compute_vertex_normals()
    rep["triangles"] = len(out.triangles)
    if options.check:
        rep["check"] = check_mesh(out)
    return out


def prepare_level_set(surface: _L, options: MeshOptions, report: dict[str, Any] | None = None) -> _L:
    """Step 0 of the module docstring: the level set to mesh.

    With ``smooth_iters > 0`` the level ``options.iso`` must lie inside the band where
    smoothing keeps φ a distance (:func:`o3d_fluidsurf.ops.smoothing.check_smoothing_iso`,
    an :class:`InputError` otherwise, whatever the method). With ``smooth_method="field"``
    returns the smoothed level set (a new object; ``surface`` is not modified) and puts
    ``smooth_volume_change`` (the node estimate, after the volume correction) and
    ``smooth_shift`` (world units) into ``report``; otherwise returns ``surface``.
    """
    if not isinstance(options, MeshOptions):
        raise InputTypeError(f"options must be a MeshOptions, got {type(options).__name__}")
    if options.smooth_iters == 0:
        return surface
    from o3d_fluidsurf.ops.smoothing import check_smoothing_iso, smooth_level_set

    check_smoothing_iso(surface, options.iso)
    if options.smooth_method != "field":
        return surface
    import time

    from o3d_fluidsurf.ops.smoothing import shift_level_set

    t0 = time.perf_counter()

    def volume_area(level: LevelSet) -> tuple[float, float]:
        m = extract_mesh_arrays(level, iso=options.iso, clean=False)
        v, f = np.asarray(m.vertices), np.asarray(m.triangles)
        if f.shape[0] == 0:
            return 0.0, 0.0
        return mesh_volume(v, f), 0.5 * float(
            np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
        )

    v0, _ = volume_area(surface)
    out = smooth_level_set(surface, options.smooth_iters)
    shift = float(out.stats["smoothing"]["shift"])
    # The node estimate of the volume misjudges thin sheets and spray; finish with
    # Newton steps on the marching-cubes volume itself (dV/dφ = −area).
    v1, area = volume_area(out)
    for _ in range(2):
        if area == 0.0 or v0 == 0.0 or abs(v1 - v0) <= 1e-4 * abs(v0):
            break
        c = (v1 - v0) / area
        out = shift_level_set(out, c)
        shift += c
        v1, area = volume_area(out)
    if report is not None:
        report["smooth_volume_change"] = (v1 - v0) / v0 if v0 else 0.0
        report["smooth_shift"] = shift
        report["smooth_seconds"] = time.perf_counter() - t0
    return out


def describe_report(report: dict[str, Any]) -> str:
    """The mesh part of a log line, e.g. ``mesh 12,345 triangles (decimated, smoothed: volume -0.02 %)``."""
    parts = []
    if "decimated_to" in report:
        parts.append(f"decimated from {report['triangles_marching_cubes']:,}")
    if "smooth_volume_change" in report:
        how = f" ({report['smooth_method']}, {report['smooth_iters']} iterations)" if "smooth_method" in report else ""
        parts.append(f"smoothed: volume {100.0 * report['smooth_volume_change']:+.3f} %{how}")
    if "aabb_triangles_removed" in report:
        parts.append("cut to the mesh AABB (open at the cut)")
    extra = f" ({'; '.join(parts)})" if parts else ""
    return f"mesh {report.get('triangles', 0):,} triangles{extra}"


def mesh_level_set(
    level: LevelSet, *, iso: float | None = None, clean: bool = True, options: MeshOptions | None = None
) -> "o3d.geometry.TriangleMesh":
    """Marching cubes of the ``iso`` level of ``level`` over its band, then ``options``.

    Parameters
    ----------
    level : LevelSet, φ on its band (a :class:`~o3d_fluidsurf.surface.FluidSurface` is one).
    iso : float or None, world units, the level to mesh (default ``options.iso``, 0).
    clean : bool, see :func:`o3d_fluidsurf.ops.meshing.extract_mesh`.
    options : MeshOptions or None: decimation, smoothing, a box cut, ∇φ normals and
        checks (:func:`apply_mesh_options`). What they did (triangle counts, the
        smoothing's volume change, the check) is in ``level.stats["mesh"]`` afterwards.

    Returns
    -------
    open3d.geometry.TriangleMesh: :func:`mesh_level_set_arrays`'s mesh (the same
    vertices, triangles and normals).

    Raises
    ------
    MeshError
        ``iso`` outside the band; the mesh AABB removes every triangle.
    """
    return mesh_level_set_arrays(level, iso=iso, clean=clean, options=options).to_open3d()


def mesh_level_set_arrays(
    level: LevelSet, *, iso: float | None = None, clean: bool = True, options: MeshOptions | None = None
) -> ArrayMesh:
    """:func:`mesh_level_set` as an :class:`ArrayMesh`: what the writers take, without
    importing Open3D unless ``options`` need it (decimation, mesh smoothing, ``check``)."""
    if options is not None and not isinstance(options, MeshOptions):
        raise InputTypeError(f"options must be a MeshOptions, got {type(options).__name__}")
    at = (options.iso if options is not None else 0.0) if iso is None else iso
    with small_pages():  # see there: fresh huge pages cost more than they save here
        if options is None:
            return extract_mesh_arrays(level, iso=at, clean=clean)
        report: dict[str, Any] = {}
        source = prepare_level_set(level, replace(options, iso=at), report)
        mesh = extract_mesh_arrays(source, iso=at, clean=clean)
        mesh = apply_mesh_options_arrays(mesh, source, options, report)
        level.stats["mesh"] = report
        return mesh
