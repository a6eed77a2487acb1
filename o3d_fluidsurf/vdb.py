"""OpenVDB input and output of a :class:`~o3d_fluidsurf.surface.FluidSurface` (SPEC §7).

File convention
---------------
One ``FloatGrid`` named ``surface`` (Houdini's name for SDFs), grid class *level set*,
a linear transform of uniform voxel size ``h`` and no translation, so voxel ``ijk`` is
the global node ``N = ijk`` at world position ``N·h`` (no half-voxel shift). The
background is ``+band``. Voxels with ``|φ| < band`` are active; everything else is
inactive and the interior is resolved with ``signedFloodFill`` so that renderers see
``-band`` inside. Grid metadata records the band (``band_voxels`` and, in double
precision, ``o3d_fluidsurf_band``), the library version and, when known, the feature
voxel size ``Δx``.

Extra grids (``write_vdb(..., extra_grids=...)``) go into the same file next to the
level set: a ``FloatGrid`` per scalar, a ``Vec3SGrid`` per 3-vector (e.g. Houdini's
``vel``), grid class *unknown*, the same transform, background 0, active exactly on
the level set's band nodes (``|φ| < band``, :func:`band_nodes`). :func:`read_vdb` still
picks the level set; :func:`read_vdb_grid` reads an extra grid back.

The bindings are imported lazily: OpenVDB ≥ 11 ships them as ``openvdb``; Debian's
OpenVDB 10 package (``python3-openvdb``) as ``pyopenvdb``. With pyopenvdb 10, never
call ``GridClass.keys()`` (or ``VectorType.keys()``): the interpreter crashes at exit
afterwards; compare against the named members (``GridClass.LEVEL_SET``) instead.
"""

from __future__ import annotations

import importlib
import math
import os
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from .blocks import BLOCK, BlockGrid
from .errors import InputError, InputTypeError, VDBError
from .params import DEFAULT_MEMORY_BUDGET_BYTES

if TYPE_CHECKING:  # pragma: no cover
    from .surface import FluidSurface

__all__ = ["INSTALL_HINT", "band_nodes", "import_openvdb", "read_vdb", "read_vdb_grid", "write_vdb"]

INSTALL_HINT = (
    "OpenVDB Python bindings are not installed. Install either OpenVDB >= 11 built with "
    "its Python module (importable as `openvdb`), or on Debian/Ubuntu "
    "`apt-get install python3-openvdb` and make its extension module visible to this "
    "interpreter (for a virtual environment: link "
    "/usr/lib/python3/dist-packages/pyopenvdb*.so into the venv's site-packages, or create "
    "the venv with --system-site-packages); it imports as `pyopenvdb`."
)

#: Metadata keys written next to the grid.
META_BAND_VOXELS = "band_voxels"
META_BAND = "o3d_fluidsurf_band"
META_VERSION = "o3d_fluidsurf_version"
META_FEATURE_VOXEL_SIZE = "feature_voxel_size"

#: Extra-grid names whose 3-vectors are velocities (OpenVDB vector type "contravariant
#: relative": they transform like displacements). Other vector grids are "invariant".
VELOCITY_GRID_NAMES = ("vel", "v", "velocity")
_COPY_GROUP = 4  # blocks per axis in one copyFromArray call (32³ voxels)
_COPY_BYTES = 32 << 20  # groups staged per batch (peak: twice this, the array and its transposed copy)

#: What ``extra_grids`` maps a grid name to: values at :func:`band_nodes` (``(M,)`` or
#: ``(M, 3)``), or a function of their world positions ``(M, 3) float64`` returning them.
ExtraGridValues = np.ndarray | Callable[[np.ndarray], Any]

#: OpenVDB coordinates are 32-bit signed integers.
_COORD_LIMIT = 2**31 - 1
#: Above this many root-level (4096³) regions in the leaves' bounding box we stop probing
#: them one by one and find them from the active values instead.
_MAX_ROOT_PROBES = 1_000_000


def import_openvdb() -> Any:
    """The OpenVDB Python module: ``openvdb`` (OpenVDB ≥ 11) or ``pyopenvdb`` (≤ 10).

    Raises
    ------
    VDBError
        Neither module can be imported; the message says how to install them.
    """
    errors = []
    for mod_name in ("openvdb", "pyopenvdb"):
        try:
            mod = importlib.import_module(mod_name)
        except ImportError as exc:  # also covers a broken extension module
            errors.append(f"{mod_name}: {exc}")
            continue
        # An unrelated package could own the name; the grid type is what we need.
        if hasattr(mod, "FloatGrid"):
            return mod
        errors.append(f"{mod_name}: has no FloatGrid")
    raise VDBError(INSTALL_HINT + " (tried " + "; ".join(errors) + ")")


def _library_version() -> str:
    try:
        from . import __version__  # type: ignore[attr-defined]
    except ImportError:  # pragma: no cover - a partial install
        return "unknown"
    return str(__version__)


def _log2dims(grid: Any) -> tuple[int, int, int]:
    """Log2 edge of (internal-1, internal-2, leaf) nodes, e.g. ``(5, 4, 3)`` for ``Tree_float_5_4_3``."""
    dims = grid.nodeLog2Dims
    dims = dims() if callable(dims) else dims
    dims = [int(d) for d in dims]
    if dims and dims[0] == 0:  # the root node reports 0
        dims = dims[1:]
    if len(dims) != 3:
        raise VDBError(f"unsupported OpenVDB tree configuration (node log2 dims {dims}); expected 3 levels below the root")
    return dims[0], dims[1], dims[2]


# --------------------------------------------------------------------------- reading helpers
class _BlockCollector:
    """Gathers the non-background 8³ blocks of a grid within a budget.

    Blocks are leaf-aligned: block coordinate ``c`` covers voxels ``8c … 8c + 7``.
    """

    def __init__(self, background: np.float32, budget_bytes: int) -> None:
        self.bg = background
        self.max_blocks = max(int(budget_bytes) // (BLOCK**3 * 4 + 8), 0)
        self.n_blocks = 0
        self.coords: list[np.ndarray] = []
        self.data: list[np.ndarray] = []

    def _reserve(self, n: int, what: str) -> None:
        self.n_blocks += n
        if self.n_blocks > self.max_blocks:
            raise VDBError(
                f"the grid holds more non-background data than the memory budget allows "
                f"({self.n_blocks:,} blocks of 8³ > {self.max_blocks:,}, at {what}): a FluidSurface stores "
                "the interior explicitly, so huge constant tiles (e.g. an unbounded interior) do not fit; "
                "raise memory_budget_bytes"
            )

    def add_constant(self, lo: np.ndarray, hi: np.ndarray, value: np.float32) -> None:
        """A constant region, voxels ``lo … hi - 1`` (both (3,) int64, multiples of 8)."""
        if value == self.bg or np.any(hi <= lo):
            return
        n = (hi - lo) // BLOCK
        self._reserve(int(np.prod(n)), f"a constant tile {tuple(lo.tolist())}…{tuple((hi - 1).tolist())}")
        rel = np.stack(np.meshgrid(*(np.arange(k, dtype=np.int64) for k in n), indexing="ij"), axis=-1)
        self.coords.append(lo // BLOCK + rel.reshape(-1, 3))
        self.data.append(np.full((int(np.prod(n)), BLOCK, BLOCK, BLOCK), value, dtype=np.float32))

    def add_dense(self, lo: np.ndarray, values: np.ndarray) -> None:
        """A dense box of voxels starting at ``lo`` (3,) int64; edges multiples of 8."""
        nb = np.asarray(values.shape) // BLOCK
        blocks = values.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK).transpose(0, 2, 4, 1, 3, 5)
        blocks = blocks.reshape(-1, BLOCK, BLOCK, BLOCK)
        keep = (blocks != self.bg).any(axis=(1, 2, 3))
        k = int(keep.sum())
        if k:
            self._reserve(k, f"the node at {tuple(lo.tolist())}")
            rel = np.stack(np.meshgrid(*(np.arange(m, dtype=np.int64) for m in nb), indexing="ij"), axis=-1)
            self.coords.append(lo // BLOCK + rel.reshape(-1, 3)[keep])
            self.data.append(blocks[keep])  # fancy indexing copies out of the caller's buffer

    def add_blocks(self, coords: np.ndarray, data: np.ndarray) -> None:
        """Blocks at block coordinates ``coords (n, 3) int64`` with values ``data (n, 8, 8, 8)``."""
        self._reserve(int(coords.shape[0]), "single voxels")
        self.coords.append(np.asarray(coords, dtype=np.int64))
        self.data.append(np.asarray(data, dtype=np.float32))

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.coords:
            return np.zeros((0, 3), np.int64), np.zeros((0, BLOCK, BLOCK, BLOCK), np.float32)
        return np.concatenate(self.coords), np.concatenate(self.data)


def _scan(grid: Any, out: _BlockCollector, lo: np.ndarray, hi: np.ndarray) -> None:
    """Collect what ``grid`` holds in voxels ``lo … hi - 1`` (both (3,) int64, multiples of 128).

    Walks the tree from the root by probing the depth at which each node's first voxel
    lives: a root tile (depth 0) or internal tile (depth 1) is constant over its extent,
    anything deeper is an internal node whose 128³ is copied out densely in one call
    (far cheaper from Python than visiting leaves or voxels).
    """
    l1, l2, l3 = _log2dims(grid)
    if l3 != 3:
        raise VDBError(f"unsupported leaf size 2^{l3}; this library stores 8³ blocks")
    span1 = 1 << (l1 + l2 + l3)  # extent of a root child (internal node, 4096)
    span2 = 1 << (l2 + l3)  # extent of its children (internal nodes, 128)
    acc = grid.getConstAccessor()
    chunk = np.empty((span2, span2, span2), dtype=np.float32)
    for o1 in _root_regions(grid, span1, lo, hi):
        r_lo = np.maximum(o1, lo)
        r_hi = np.minimum(o1 + span1, hi)
        if np.any(r_hi <= r_lo):
            continue
        ijk1 = (int(o1[0]), int(o1[1]), int(o1[2]))
        depth = acc.getValueDepth(ijk1)
        if depth < 0:
            continue
        if depth == 0:  # a root tile
            out.add_constant(r_lo, r_hi, np.float32(acc.getValue(ijk1)))
            continue
        axes = [np.arange(r_lo[d], r_hi[d], span2, dtype=np.int64) for d in range(3)]
        origins = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        ijks = list(map(tuple, origins.tolist()))
        # map() over the bound methods keeps the (up to 32768) probes out of the interpreter loop.
        d2 = np.fromiter(map(acc.getValueDepth, ijks), dtype=np.int64, count=len(ijks))
        tiles = np.flatnonzero(d2 == 1)
        vals = np.fromiter(map(acc.getValue, [ijks[k] for k in tiles]), dtype=np.float32, count=tiles.size)
        for k, v in zip(tiles[vals != out.bg], vals[vals != out.bg]):
            out.add_constant(origins[k], origins[k] + span2, v)
        for k in np.flatnonzero(d2 >= 2):
            grid.copyToArray(chunk, ijk=ijks[k])
            out.add_dense(origins[k], chunk)


def _scan_values(grid: Any, out: _BlockCollector) -> None:
    """Collect every tile and voxel of ``grid`` by iterating its values (for sparse leftovers).

    One Python step per tile slot or voxel: used only once the leaves' region has been
    cleared, when what is left is a few internal nodes of tiles.
    """
    bg = out.bg
    voxels: dict[tuple[int, int, int], float] = {}
    for item in grid.citerAllValues():
        v = np.float32(item.value)
        if v == bg:
            continue
        vmin = np.asarray(item.min, dtype=np.int64)
        vmax = np.asarray(item.max, dtype=np.int64) + 1
        if np.any(vmin % BLOCK) or np.any(vmax % BLOCK):
            voxels[(int(vmin[0]), int(vmin[1]), int(vmin[2]))] = float(v)
            if np.any(vmax - vmin != 1):  # pragma: no cover - tiles are leaf-aligned
                raise VDBError(f"unexpected unaligned tile {tuple(vmin.tolist())}…{tuple(vmax.tolist())}")
        else:
            out.add_constant(vmin, vmax, v)
    if voxels:
        ijk = np.array(list(voxels.keys()), dtype=np.int64)
        vals = np.array(list(voxels.values()), dtype=np.float32)
        g = BlockGrid.from_points(ijk, vals, fill=float(bg), dtype=np.float32)
        out.add_blocks(g.coords, g.data)


def _root_regions(grid: Any, span1: int, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """Origins (3,) int64 of the root-level regions that may hold data within ``lo … hi - 1``."""
    first = np.floor_divide(lo, span1)
    counts = np.floor_divide(hi - 1, span1) - first + 1
    if np.any(counts <= 0):
        return []
    if int(np.prod(counts)) <= _MAX_ROOT_PROBES:
        rel = np.stack(np.meshgrid(*(np.arange(int(c), dtype=np.int64) for c in counts), indexing="ij"), axis=-1)
        return list((first + rel.reshape(-1, 3)) * span1)
    # Leaves spread very sparsely over a huge box: find the regions from the active values
    # instead (this misses leaves without any active voxel, which a level set lacks).
    seen: set[tuple[int, ...]] = set()
    for item in grid.citerOnValues():
        seen.add(tuple(int(x) // span1 * span1 for x in item.min))
    return [np.asarray(o, dtype=np.int64) for o in sorted(seen)]


def _collect_blocks(
    grid: Any, budget_bytes: int, *, destructive: bool = False, beyond_leaves: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Every 8³ leaf-aligned block of ``grid`` whose values are not all the background.

    Leaves and tiles (active or not) are read alike: a tile of value ``v ≠ background``
    becomes blocks filled with ``v``; this is how an interior stored as inactive
    negative tiles turns into the ``-band`` blocks a :class:`FluidSurface` needs.

    The region around the leaves is read first; then, if ``beyond_leaves``, that region
    is cleared (in a copy unless ``destructive``) and, should anything be left (tiles
    beyond the leaves), the rest is read by iterating its values.

    Returns
    -------
    coords : (K, 3) int64, block coordinates in voxel index space (voxel ``ijk // 8``).
    data : (K, 8, 8, 8) float32, the values of each block, indexed ``[x, y, z]``.
    """
    bg = np.float32(grid.background)
    out = _BlockCollector(bg, budget_bytes)
    span2 = 1 << sum(_log2dims(grid)[1:])
    rest = grid
    if grid.leafCount() > 0:
        llo, lhi = (np.asarray(c, dtype=np.int64) for c in grid.evalLeafBoundingBox())
        lo = np.floor_divide(llo, span2) * span2
        hi = (np.floor_divide(lhi, span2) + 1) * span2
        _scan(grid, out, lo, hi)
        if not beyond_leaves:
            return out.result()
        rest = grid if destructive else grid.deepCopy()
        rest.fill(tuple(int(x) for x in lo), tuple(int(x) for x in hi - 1), float(bg), False)
        rest.prune(0)
    if not rest.empty():
        _scan_values(rest, out)
    return out.result()


def _transform_offset(grid: Any) -> tuple[float, np.ndarray]:
    """Voxel size ``h`` and the integer voxel offset ``s`` (3,) int64 with world = (ijk + s)·h."""
    tr = grid.transform
    linear = getattr(tr, "isLinear", True)
    if not (linear() if callable(linear) else linear):
        raise VDBError("the grid's transform is not linear (e.g. a frustum); only uniform linear transforms are supported")
    vs = np.asarray(tr.voxelSize(), dtype=np.float64).reshape(3)
    h = float(vs[0])
    if not (np.all(np.isfinite(vs)) and h > 0 and np.allclose(vs, h, rtol=1e-9, atol=0.0)):
        raise VDBError(f"the grid's voxel size {tuple(vs.tolist())} is not uniform; FluidSurface needs cubic voxels")
    o = np.asarray(tr.indexToWorld((0.0, 0.0, 0.0)), dtype=np.float64)
    axes = np.stack([np.asarray(tr.indexToWorld(tuple(float(x) for x in e)), np.float64) - o for e in np.eye(3)])
    tol = 1e-9 * h + 1e-13 * float(np.abs(o).max())
    if not np.allclose(axes, h * np.eye(3), rtol=0.0, atol=tol):
        raise VDBError("the grid's transform rotates, shears or mirrors the index space; only axis-aligned transforms are supported")
    s = o / h
    si = np.rint(s)
    if np.abs(s - si).max() > 1e-6:
        raise VDBError(
            f"the grid's transform translates index space by {tuple(s.tolist())} voxels, not a whole number "
            "(e.g. a cell-centred grid): nodes must sit at N·h; resample the grid first"
        )
    return h, si.astype(np.int64)


# ----------------------------------------------------------------------------------- read
def read_vdb(
    path: str | os.PathLike[str],
    name: str | None = None,
    *,
    memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET_BYTES,
) -> "FluidSurface":
    """Read a float level set from an OpenVDB file into a :class:`FluidSurface`.

    Reads files written by :func:`write_vdb` exactly, and other OpenVDB level sets
    (e.g. from ``createLevelSetFromPolygons``, Houdini or Blender) whose transform is a
    uniform scale plus a whole number of voxels of translation. Tiles count like voxels:
    an interior stored as inactive negative tiles reads negative.

    Parameters
    ----------
    path : path of the ``.vdb`` file.
    name : str or None, the grid to read; default the first float level-set grid (or,
        failing that, the first float grid).
    memory_budget_bytes : int, refuse grids whose non-background blocks would need more
        memory than this.

    Returns
    -------
    FluidSurface with ``voxel_size`` = the grid's voxel size, ``band`` = its background,
    and ``stats`` holding ``source``, ``vdb_grid`` and ``vdb_metadata``.

    Raises
    ------
    VDBError
        Missing bindings or file, not a VDB file, no (such) float grid, a fog volume, a
        non-positive background, an unsupported transform, or too much data.
    InputError
        ``name`` is not a string.
    """
    from .surface import FluidSurface

    fspath = os.fspath(path)
    if not os.path.exists(fspath):
        raise VDBError(f"no such VDB file: {fspath!r}")
    if not os.path.isfile(fspath):
        raise VDBError(f"not a regular file: {fspath!r}")
    vdb = import_openvdb()
    try:
        metas = list(vdb.readAllGridMetadata(fspath))
    except (OSError, RuntimeError, ValueError, KeyError, IndexError) as exc:
        raise VDBError(f"{fspath!r} is not a readable OpenVDB file: {exc}") from exc

    def describe() -> str:
        return ", ".join(f"{g.name!r} ({type(g).__name__}, {g.gridClass})" for g in metas) or "none"

    if name is not None:
        if not isinstance(name, str):
            raise InputError(f"grid name must be a str, got {type(name).__name__}")
        named = [g for g in metas if g.name == name]
        if not named:
            raise VDBError(f"{fspath!r} has no grid named {name!r}; grids: {describe()}")
        floats = [g for g in named if isinstance(g, vdb.FloatGrid)]
        if not floats:
            raise VDBError(f"grid {name!r} in {fspath!r} is a {type(named[0]).__name__}, not a FloatGrid")
        chosen = floats[0]
    else:
        floats = [g for g in metas if isinstance(g, vdb.FloatGrid)]
        if not floats:
            raise VDBError(f"{fspath!r} holds no float grid; grids: {describe()}")
        level_sets = [g for g in floats if g.gridClass == vdb.GridClass.LEVEL_SET]
        chosen = (level_sets or floats)[0]
    if chosen.gridClass in (vdb.GridClass.FOG_VOLUME, vdb.GridClass.STAGGERED):
        raise VDBError(
            f"grid {chosen.name!r} in {fspath!r} has class {chosen.gridClass!r}, not a level set (signed distance)"
        )
    try:
        grid = vdb.read(fspath, chosen.name)
    except (OSError, RuntimeError, ValueError, KeyError, IndexError) as exc:
        raise VDBError(f"cannot read grid {chosen.name!r} from {fspath!r}: {exc}") from exc
    if not isinstance(grid, vdb.FloatGrid):
        # Another grid of the same name came first; readAll keeps them all apart.
        grids, _ = vdb.readAll(fspath)
        candidates = [g for g in grids if g.name == chosen.name and isinstance(g, vdb.FloatGrid)]
        if not candidates:  # pragma: no cover - the metadata said there is one
            raise VDBError(f"cannot find float grid {chosen.name!r} in {fspath!r}")
        grid = candidates[0]

    bg = float(grid.background)
    if not math.isfinite(bg) or bg <= 0:
        raise VDBError(
            f"grid {chosen.name!r} has background {bg}; a level set's background is the positive band half-width"
        )
    meta = dict(grid.metadata)
    band = bg
    stored_band = meta.get(META_BAND)
    # Our files keep the band in double precision: take it when it is the background's value.
    if isinstance(stored_band, (int, float)) and np.float32(stored_band) == np.float32(bg) and stored_band > 0:
        band = float(stored_band)
    h, shift = _transform_offset(grid)

    coords, data = _collect_blocks(grid, memory_budget_bytes, destructive=True)
    if not np.isfinite(data).all():
        raise VDBError(f"grid {chosen.name!r} in {fspath!r} holds non-finite values")
    band32 = np.float32(band)
    np.clip(data, -band32, band32, out=data)
    if coords.shape[0]:
        base = coords.min(axis=0)
        local = coords - base
        origin_index = base * BLOCK + shift
    else:
        local = coords
        origin_index = shift
    stats: dict[str, Any] = {
        "source": fspath,
        "vdb_grid": str(grid.name),
        "vdb_metadata": {str(k): v for k, v in meta.items()},
    }
    fvs = meta.get(META_FEATURE_VOXEL_SIZE)
    if isinstance(fvs, (int, float)) and fvs > 0:
        stats["feature_voxel_size"] = float(fvs)
    return FluidSurface(BlockGrid.from_blocks(local, data, fill=band), h, origin_index, band, stats)


# ---------------------------------------------------------------------------------- write
def _write_file(vdb: Any, path: str, grids: list[Any]) -> None:
    """Write the grids to ``path`` (a separate function so tests can make it fail)."""
    vdb.write(path, grids)


def band_nodes(surface: "FluidSurface") -> np.ndarray:
    """The global node indices (OpenVDB voxel ``ijk``) where ``|φ| < band``, block by block.

    These are the level set's active voxels as :func:`write_vdb` writes them (less the
    few ``±band`` voxels it activates to keep the flood fill exact) and where the extra
    grids are active. World position of node ``ijk``: ``ijk · surface.voxel_size``.

    Returns
    -------
    nodes : (M, 3) int64.
    """
    band32 = np.float32(surface.band)
    data = np.clip(np.asarray(surface.grid.data, dtype=np.float32), -band32, band32)
    k, i, j, l = np.nonzero(np.abs(data) < band32)
    return surface.grid.coords[k] * BLOCK + np.stack([i, j, l], axis=1) + surface.origin_index


def _extra_values(name: str, spec: Any, nodes: np.ndarray, h: float) -> np.ndarray:
    """The float32 values ``(M,)`` or ``(M, 3)`` of extra grid ``name`` at ``nodes``."""
    m = nodes.shape[0]
    values = spec(nodes.astype(np.float64) * h) if callable(spec) else spec
    arr = np.asarray(values)
    if arr.dtype.kind not in "fiu":
        raise InputError(f"extra grid {name!r}: values must be numbers, got dtype {arr.dtype}")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if not (arr.shape == (m,) or arr.shape == (m, 3)):
        raise InputError(
            f"extra grid {name!r}: values must have shape ({m},) or ({m}, 3) — one per band node, see band_nodes() — "
            f"got {arr.shape}"
        )
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise InputError(f"extra grid {name!r}: values must be finite (as float32)")
    return arr


def _groups_per_batch(tail: tuple[int, ...]) -> int:
    """Dense groups of :func:`_copy_groups` staged at a time (``_COPY_BYTES`` of them)."""
    edge = _COPY_GROUP * BLOCK
    return max(1, _COPY_BYTES // (4 * edge**3 * int(np.prod(tail, dtype=np.int64))))


def _copy_groups(grid: Any, origins: np.ndarray, dense: np.ndarray, tolerance: Any) -> None:
    """``copyFromArray`` of each dense group ``dense[q]`` at voxel ``origins[q]``.

    One call per group of ``_COPY_GROUP³`` leaves instead of one per leaf: each call has
    a fixed cost of ~30–70 µs (measured), most of the writer's time when it was paid
    per leaf. A call sets every voxel of its box (values within ``tolerance`` of the
    background become inactive background), except that leaf-sized parts holding only
    background are skipped and keep what was there: groups must not overlap.

    Parameters
    ----------
    origins : (G, 3) int64, voxel ijk of each group's first voxel.
    dense : (G, E, E, E) or (G, E, E, E, 3) float32, the groups' values.
    """
    for q in range(origins.shape[0]):
        grid.copyFromArray(dense[q], ijk=tuple(int(x) for x in origins[q]), tolerance=tolerance)


def _copy_blocks(
    grid: Any, coords: np.ndarray, origin: np.ndarray, data: np.ndarray, hide: np.ndarray, fill: np.float32
) -> None:
    """Copy 8³ blocks of a level set into ``grid`` through :func:`_copy_groups`.

    Block ``k`` holds the voxels ``origin + coords[k]·8 + [0, 8)³``; its nodes flagged in
    ``hide`` are written as ``fill``, the grid's background at this point, as are the
    absent blocks of a group, so they make no voxels. Blocks hidden entirely are left out.
    The values are staged one batch of groups at a time (no full copy of ``data``).

    Parameters
    ----------
    coords : (K, 3) int64, distinct block coordinates.
    origin : (3,) int64, voxel ijk of block coordinate (0, 0, 0)'s first node.
    data : (K, 8, 8, 8) float32, the values of each block.
    hide : (K, 8, 8, 8) bool, nodes written as ``fill``.
    """
    keep = np.flatnonzero(~hide.all(axis=(1, 2, 3)))
    if keep.size == 0:
        return
    g, edge = _COPY_GROUP, _COPY_GROUP * BLOCK
    kept = coords[keep]
    group = np.floor_divide(kept, g)
    keys, inverse = np.unique(group, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    starts = np.searchsorted(inverse[order], np.arange(keys.shape[0] + 1))
    local = kept - group * g
    per = _groups_per_batch(())
    for q0 in range(0, keys.shape[0], per):
        q1 = min(keys.shape[0], q0 + per)
        rows = order[starts[q0] : starts[q1]]
        dense = np.full((q1 - q0, g, g, g, BLOCK, BLOCK, BLOCK), fill, dtype=np.float32)
        li = local[rows]
        k = keep[rows]
        dense[inverse[rows] - q0, li[:, 0], li[:, 1], li[:, 2]] = np.where(hide[k], fill, data[k])
        dense = np.ascontiguousarray(dense.transpose(0, 1, 4, 2, 5, 3, 6)).reshape(q1 - q0, edge, edge, edge)
        _copy_groups(grid, origin + keys[q0:q1] * edge, dense, 0.0)


def _build_extra_grid(vdb: Any, name: str, nodes: np.ndarray, values: np.ndarray, h: float) -> Any:
    """A FloatGrid or Vec3SGrid, active exactly at ``nodes`` (M, 3) with ``values`` (M,) / (M, 3)."""
    vector = values.ndim == 2
    # Voxels are copied in against a sentinel background, so that values equal to the
    # final background 0 (a fluid at rest) still become active; the background is then
    # changed to 0 in C++ (which also rewrites the inactive sentinels), not voxel by voxel.
    sentinel = np.float32(np.finfo(np.float32).max)
    if values.size and bool((values == sentinel).any()):  # pragma: no cover - a value at float32's maximum
        raise InputError(f"extra grid {name!r}: values must be below float32's largest value")
    if vector:
        grid = vdb.Vec3SGrid((float(sentinel),) * 3)
        grid.vectorType = (
            vdb.VectorType.CONTRAVARIANT_RELATIVE if name.lower() in VELOCITY_GRID_NAMES else vdb.VectorType.INVARIANT
        )
        tolerance: Any = (0.0, 0.0, 0.0)
        shape: tuple[int, ...] = (BLOCK, BLOCK, BLOCK, 3)
    else:
        grid = vdb.FloatGrid(float(sentinel))
        tolerance = 0.0
        shape = (BLOCK, BLOCK, BLOCK)
    grid.name = name
    grid.gridClass = vdb.GridClass.UNKNOWN
    grid.transform = vdb.createLinearTransform(voxelSize=h)
    version = _library_version()
    grid.creator = f"o3d_fluidsurf {version}"
    grid[META_VERSION] = version
    zero = (0.0, 0.0, 0.0) if vector else 0.0
    if nodes.shape[0] == 0:
        grid.background = zero
        return grid
    edge = _COPY_GROUP * BLOCK
    groups = np.floor_divide(nodes, edge)
    order = np.lexsort((groups[:, 2], groups[:, 1], groups[:, 0]))
    nodes, values, groups = nodes[order], values[order], groups[order]
    starts = np.flatnonzero(np.r_[True, np.any(groups[1:] != groups[:-1], axis=1)])
    starts = np.r_[starts, nodes.shape[0]]
    local = nodes - groups * edge
    per = _groups_per_batch(shape[3:])
    for q0 in range(0, starts.size - 1, per):
        q1 = min(starts.size - 1, q0 + per)
        rows = slice(int(starts[q0]), int(starts[q1]))
        dense = np.full((q1 - q0, edge, edge, edge) + shape[3:], sentinel, dtype=np.float32)
        slot = np.repeat(np.arange(q1 - q0), np.diff(starts[q0 : q1 + 1]))
        li = local[rows]
        dense[slot, li[:, 0], li[:, 1], li[:, 2]] = values[rows]
        _copy_groups(grid, groups[starts[q0:q1]] * edge, dense, tolerance)
    grid.background = zero
    return grid


def _build_grid(vdb: Any, surface: "FluidSurface", name: str) -> Any:
    """The OpenVDB level set of ``surface``, checked voxel for voxel against it.

    Only the narrow band goes in as voxels: ``-band`` nodes are written as background so
    that they stay inactive, and ``signedFloodFill`` then gives them, and the interior
    tiles, ``-band`` again. Flood fill takes each inactive value's sign from a
    face-adjacent neighbour, so the few ``±band`` nodes that touch a node of the other
    sign (where a field jumps, e.g. a band cut off by the stored region or a noisy
    network output) are written as *active* voxels: with them in place the fill is
    exact everywhere (see :func:`_sign_violations`).
    """
    h = float(surface.voxel_size)
    band = float(surface.band)
    band32 = np.float32(band)
    sgrid = surface.grid
    if sgrid.block != BLOCK:
        raise InputError(f"surface blocks must be {BLOCK}³ (OpenVDB leaves), got {sgrid.block}³")
    data = np.clip(np.asarray(sgrid.data, dtype=np.float32), -band32, band32)
    if not np.isfinite(data).all():
        raise InputError("surface values must be finite")
    origins = sgrid.coords * BLOCK + surface.origin_index  # (K, 3) voxel ijk of each block's node 0
    if origins.shape[0] and (origins.min() < -_COORD_LIMIT or origins.max() + BLOCK > _COORD_LIMIT):
        raise VDBError("the surface's node indices do not fit OpenVDB's 32-bit coordinates")

    grid = vdb.FloatGrid(band)
    grid.name = name
    grid.gridClass = vdb.GridClass.LEVEL_SET
    grid.transform = vdb.createLinearTransform(voxelSize=h)
    version = _library_version()
    grid.creator = f"o3d_fluidsurf {version}"

    keep_on, outside_on = _sign_violations(sgrid, data, band32)
    hide = (data <= -band32) & ~keep_on  # written as background, restored by the fill
    _copy_blocks(grid, sgrid.coords, surface.origin_index, data, hide, band32)
    # +band nodes next to inside nodes: active so the fill cannot carry "inside" past them.
    k, i, j, l = np.nonzero(keep_on & (data >= band32))
    plus = np.concatenate([origins[k] + np.stack([i, j, l], axis=1), outside_on + surface.origin_index])
    acc = grid.getAccessor()
    for ijk in plus.tolist():
        acc.setValueOn(tuple(ijk), float(band32))
    grid.signedFloodFill()
    grid.prune(0)  # constant inactive leaves (e.g. all -band) become tiles

    _verify_and_fix(grid, surface, data, origins)

    grid[META_BAND_VOXELS] = band / h
    grid[META_BAND] = band
    grid[META_VERSION] = version
    fvs = surface.stats.get(META_FEATURE_VOXEL_SIZE) if isinstance(surface.stats, dict) else None
    if isinstance(fvs, (int, float)) and not isinstance(fvs, bool) and math.isfinite(fvs) and fvs > 0:
        grid[META_FEATURE_VOXEL_SIZE] = float(fvs)
    return grid


def _sign_violations(sgrid: BlockGrid, data: np.ndarray, band32: np.float32) -> tuple[np.ndarray, np.ndarray]:
    """The ``±band`` nodes with a face neighbour of the other sign.

    Signed flood fill gives each inactive voxel and tile the sign of a face-adjacent
    neighbour along its scanline (or, for the tiles ahead of the first child, of one
    adjacent to them). That is right everywhere when no inactive node has a face
    neighbour of the other sign (``φ < 0`` versus not) — true of every proper narrow
    band, where ``|φ|`` changes by at most ``h < band`` between neighbours. Nodes that
    break it are returned here so the writer can make them active. Absent nodes count as
    ``+band``; only pairs touching a stored block can break it.

    Parameters
    ----------
    data : (K, 8, 8, 8) float32, ``sgrid``'s values clamped to ±band.

    Returns
    -------
    stored : (K, 8, 8, 8) bool, stored ``±band`` nodes that break the rule.
    absent : (M, 3) int64, local indices of absent nodes (``+band``) next to inside nodes.
    """
    neg = data < 0
    inactive = np.abs(data) >= band32
    mark = np.zeros(data.shape, dtype=bool)
    coords = sgrid.coords
    r = np.arange(BLOCK, dtype=np.int64)
    rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1)  # (B, B, B, 3) local node of each entry
    absent: list[np.ndarray] = [np.zeros((0, 3), np.int64)]
    for axis in range(3):
        # Views with the axis under test first (after the block index); writes go through.
        n_, i_, m_ = (np.moveaxis(x, axis + 1, 1) for x in (neg, inactive, mark))
        rel_ = np.moveaxis(rel, axis, 0)
        step = np.zeros(3, dtype=np.int64)
        step[axis] = 1
        # Pairs inside a block.
        diff = n_[:, :-1] != n_[:, 1:]
        m_[:, :-1] |= diff & i_[:, :-1]
        m_[:, 1:] |= diff & i_[:, 1:]
        # Pairs across the upper face, to a stored neighbour ...
        up = sgrid.lookup(coords + step)
        k = np.flatnonzero(up >= 0)
        u = up[k]
        diff = n_[k, -1] != n_[u, 0]
        m_[k, -1] |= diff & i_[k, -1]
        m_[u, 0] |= diff & i_[u, 0]
        # ... or to an absent one (+band: not inside, inactive), and likewise below.
        for face, blocks, offset in ((-1, np.flatnonzero(up < 0), step), (0, None, -step)):
            if blocks is None:
                blocks = np.flatnonzero(sgrid.lookup(coords - step) < 0)
            inside = n_[blocks, face]  # (n, B, B)
            m_[blocks, face] |= inside & i_[blocks, face]
            b_, p, q = np.nonzero(inside)
            absent.append(coords[blocks[b_]] * BLOCK + rel_[face][p, q] + offset)
    nodes = np.concatenate(absent)
    if nodes.shape[0]:
        nodes = np.unique(nodes, axis=0)
    return mark, nodes


def _verify_and_fix(grid: Any, surface: "FluidSurface", data: np.ndarray, origins: np.ndarray) -> None:
    """Make sure the grid reads back exactly as ``surface``; repair it where it does not.

    A safety net under the flood-fill argument of :func:`_sign_violations`: everything
    beyond the leaves must be background (every non-``+band`` node of the surface lies
    within them), and around the leaves the grid is read back the way :func:`read_vdb`
    does and compared with the surface both ways; differing voxels are rewritten.

    Parameters
    ----------
    data : (K, 8, 8, 8) float32, the surface's block values clamped to ±band.
    origins : (K, 3) int64, voxel ijk of local node 0 of each block.
    """
    band32 = np.float32(surface.band)
    bg32 = np.float32(grid.background)
    span2 = 1 << sum(_log2dims(grid)[1:])
    if grid.leafCount() > 0:
        llo, lhi = (np.asarray(c, dtype=np.int64) for c in grid.evalLeafBoundingBox())
        lo = np.floor_divide(llo, span2) * span2
        hi = (np.floor_divide(lhi, span2) + 1) * span2
        rest = grid.deepCopy()
        rest.fill(tuple(int(x) for x in lo), tuple(int(x) for x in hi - 1), float(bg32), False)
        rest.prune(0)
    else:
        rest = grid
    if not rest.empty():
        stray = [(item.min, item.max) for item in rest.citerAllValues() if np.float32(item.value) != bg32]
        for vmin, vmax in stray:
            grid.fill(tuple(vmin), tuple(vmax), float(bg32), False)
    budget = max(DEFAULT_MEMORY_BUDGET_BYTES, 4 * int(data.nbytes))
    acc = grid.getAccessor()
    r = np.arange(BLOCK, dtype=np.int64)
    rel = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1)  # (B, B, B, 3)
    batch = 4096
    for attempt in range(2):
        bad_nodes: list[np.ndarray] = [np.zeros((0, 3), np.int64)]
        bad_vals: list[np.ndarray] = [np.zeros(0, np.float32)]
        coords, got = _collect_blocks(grid, budget, beyond_leaves=False)
        readback = BlockGrid.from_blocks(coords, got, fill=float(bg32))  # indexed by voxel ijk
        # Every block read back against the surface ...
        for s in range(0, coords.shape[0], batch):
            lows = coords[s : s + batch] * BLOCK
            want = surface.grid.gather_boxes(lows - surface.origin_index, BLOCK).astype(np.float32)
            want = np.clip(want, -band32, band32)
            k, i, j, l = np.nonzero(want != got[s : s + batch])
            bad_nodes.append(lows[k] + rel[i, j, l])
            bad_vals.append(want[k, i, j, l])
        # ... and every block the surface holds against the grid.
        for s in range(0, origins.shape[0], batch):
            lows = origins[s : s + batch]
            have = readback.gather_boxes(lows, BLOCK)
            k, i, j, l = np.nonzero(have != data[s : s + batch])
            bad_nodes.append(lows[k] + rel[i, j, l])
            bad_vals.append(data[s : s + batch][k, i, j, l])
        nodes = np.concatenate(bad_nodes)
        if nodes.shape[0] == 0:
            return
        if attempt == 1:
            raise VDBError(f"internal error: {nodes.shape[0]} voxels of the written grid differ from the surface")
        nodes, first = np.unique(nodes, axis=0, return_index=True)
        vals = np.concatenate(bad_vals)[first]
        for ijk, v in zip(nodes.tolist(), vals.tolist()):
            if -band32 < v < band32:
                acc.setValueOn(tuple(ijk), v)
            else:
                acc.setValueOff(tuple(ijk), v)


def write_vdb(
    surface: "FluidSurface",
    path: str | os.PathLike[str],
    name: str = "surface",
    *,
    extra_grids: Mapping[str, ExtraGridValues] | None = None,
) -> None:
    """Write ``surface`` as an OpenVDB level set (SPEC §7), atomically, with optional extra grids.

    The grid goes to a temporary file in the target directory that is moved over
    ``path`` with :func:`os.replace` (:func:`o3d_fluidsurf.io.atomic_output`): readers
    never see a partial file, and on any failure neither a new file nor the temporary
    is left, while an existing ``path`` is kept unchanged.

    Parameters
    ----------
    surface : FluidSurface, the narrow band to write.
    path : destination ``.vdb`` path (its directory must exist).
    name : str, grid name (default ``"surface"``, Houdini's convention for SDFs).
    extra_grids : mapping grid name → values, or None
        Further grids in the same file (e.g. ``{"vel": ...}``), active on the band
        nodes :func:`band_nodes` ``(M, 3)``. Values: an array ``(M,)`` (→ FloatGrid) or
        ``(M, 3)`` (→ Vec3SGrid, vector type *contravariant relative* for the names
        in :data:`VELOCITY_GRID_NAMES`, else *invariant*), or a callable taking the
        nodes' world positions ``(M, 3) float64`` and returning such an array (e.g.
        interpolated particle attributes, :mod:`o3d_fluidsurf.attributes`). Stored as
        float32.

    Raises
    ------
    VDBError
        Bindings missing, the directory does not exist, ``path`` is a directory, or
        writing failed.
    InputError
        ``name`` is empty or not a string; an extra grid's name is empty, repeats
        ``name``, or its values have the wrong shape or are not finite.
    InputTypeError
        ``surface`` is not a FluidSurface, or ``extra_grids`` not a mapping.
    """
    from .io import atomic_output
    from .surface import FluidSurface

    if not isinstance(surface, FluidSurface):
        raise InputTypeError(f"surface must be a FluidSurface, got {type(surface).__name__}")
    if not isinstance(name, str) or not name:
        raise InputError(f"grid name must be a non-empty str, got {name!r}")
    if extra_grids is not None and not isinstance(extra_grids, Mapping):
        raise InputTypeError(f"extra_grids must be a mapping grid name → values, got {type(extra_grids).__name__}")
    extras = dict(extra_grids or {})
    for extra_name in extras:
        if not isinstance(extra_name, str) or not extra_name:
            raise InputError(f"extra grid names must be non-empty str, got {extra_name!r}")
        if extra_name == name:
            raise InputError(f"extra grid {extra_name!r} has the level set's name; choose another")
    fspath = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(fspath))
    if not os.path.isdir(parent):  # before the (possibly long) grid build
        raise VDBError(f"cannot write {fspath!r}: directory {parent!r} does not exist")
    if os.path.isdir(fspath):
        raise VDBError(f"cannot write {fspath!r}: it is a directory")
    vdb = import_openvdb()
    grids = [_build_grid(vdb, surface, name)]
    if extras:
        nodes = band_nodes(surface)
        h = float(surface.voxel_size)
        for extra_name, spec in extras.items():
            values = _extra_values(extra_name, spec, nodes, h)
            grids.append(_build_extra_grid(vdb, extra_name, nodes, values, h))
    try:
        with atomic_output(fspath) as tmp:
            _write_file(vdb, os.fspath(tmp), grids)
            with open(tmp, "rb") as fh:  # on disk before it replaces the old file
                os.fsync(fh.fileno())
    except VDBError:
        raise
    except Exception as exc:
        raise VDBError(f"writing {fspath!r} failed: {exc}") from exc


def read_vdb_grid(path: str | os.PathLike[str], name: str) -> tuple[np.ndarray, np.ndarray, float]:
    """The active voxels of one float or Vec3 grid (e.g. an extra grid of :func:`write_vdb`).

    Visits every active value from Python, so it is meant for checks and modest grids
    (about a million voxels per second), not for bulk loading.

    Parameters
    ----------
    path : the ``.vdb`` file.
    name : str, the grid's name.

    Returns
    -------
    ijk : (M, 3) int64, voxel indices, sorted lexicographically.
    values : (M,) float32 (FloatGrid) or (M, 3) float32 (Vec3SGrid).
    voxel_size : float, the grid's uniform voxel size (world position = ``ijk · voxel_size``
        for our files).

    Raises
    ------
    VDBError
        Missing file or bindings, no grid ``name``, a grid type other than float/Vec3.
    """
    fspath = os.fspath(path)
    if not os.path.isfile(fspath):
        raise VDBError(f"no such VDB file: {fspath!r}")
    if not isinstance(name, str):
        raise InputError(f"grid name must be a str, got {type(name).__name__}")
    vdb = import_openvdb()
    try:
        grids, _ = vdb.readAll(fspath)
    except (OSError, RuntimeError, ValueError, KeyError, IndexError) as exc:
        raise VDBError(f"{fspath!r} is not a readable OpenVDB file: {exc}") from exc
    named = [g for g in grids if g.name == name]
    if not named:
        shown = ", ".join(f"{g.name!r} ({type(g).__name__})" for g in grids) or "none"
        raise VDBError(f"{fspath!r} has no grid named {name!r}; grids: {shown}")
    grid = named[0]
    if not isinstance(grid, (vdb.FloatGrid, vdb.Vec3SGrid)):
        raise VDBError(f"grid {name!r} in {fspath!r} is a {type(grid).__name__}; only FloatGrid and Vec3SGrid are read")
    vector = isinstance(grid, vdb.Vec3SGrid)
    ijk: list[tuple[int, int, int]] = []
    vals: list[Any] = []
    for item in grid.citerOnValues():
        lo, hi = item.min, item.max
        if tuple(lo) == tuple(hi):
            ijk.append(tuple(lo))
            vals.append(item.value)
            continue
        # An active tile: every voxel it covers.
        axes = [np.arange(int(lo[d]), int(hi[d]) + 1) for d in range(3)]
        cover = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        ijk.extend(map(tuple, cover.tolist()))
        vals.extend([item.value] * cover.shape[0])
    nodes = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    values = np.asarray(vals, dtype=np.float32).reshape((-1, 3) if vector else (-1,))
    order = np.lexsort((nodes[:, 2], nodes[:, 1], nodes[:, 0]))
    vs = np.asarray(grid.transform.voxelSize(), dtype=np.float64).reshape(3)
    return nodes[order], values[order], float(vs[0])
