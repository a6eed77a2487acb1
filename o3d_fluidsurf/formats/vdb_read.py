"""Reading OpenVDB level sets back into block grids."""

from __future__ import annotations

import importlib
import math
import os
import signal
import sys
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError, VDBError
from o3d_fluidsurf.params import DEFAULT_MEMORY_BUDGET_BYTES
from o3d_fluidsurf.structures.blocks import BLOCK, BlockGrid
from o3d_fluidsurf.structures.level_set import LevelSet

#: Above this many root-level (4096³) regions in the leaves' bounding box we stop probing
#: them one by one and find them from the active values instead.
_MAX_ROOT_PROBES = 1_000_000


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


#: OpenVDB coordinates are 32-bit signed integers.
COORD_LIMIT = 2**31 - 1


def _import_quietly(name: str) -> Any:
    """Import ``name`` with SIGINT and SIGTERM held: a Python signal handler that runs in
    the extension's initialisation leaves it half made ("SystemError: initialization of
    pyopenvdb raised unreported exception"). A held signal arrives right after."""
    if name in sys.modules:
        return sys.modules[name]
    held = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        return importlib.import_module(name)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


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
            mod = _import_quietly(mod_name)
        except ImportError as exc:  # also covers a broken extension module
            errors.append(f"{mod_name}: {exc}")
            continue
        # An unrelated package could own the name; the grid type is what we need.
        if hasattr(mod, "FloatGrid"):
            return mod
        errors.append(f"{mod_name}: has no FloatGrid")
    raise VDBError(INSTALL_HINT + " (tried " + "; ".join(errors) + ")")


def log2dims(grid: Any) -> tuple[int, int, int]:
    """Log2 edge of (internal-1, internal-2, leaf) nodes, e.g. ``(5, 4, 3)`` for ``Tree_float_5_4_3``."""
    dims = grid.nodeLog2Dims
    dims = dims() if callable(dims) else dims
    dims = [int(d) for d in dims]
    if dims and dims[0] == 0:  # the root node reports 0
        dims = dims[1:]
    if len(dims) != 3:
        raise VDBError(
            f"unsupported OpenVDB tree configuration (node log2 dims {dims}); expected 3 levels below the root"
        )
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
    l1, l2, l3 = log2dims(grid)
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


def collect_blocks(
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
    span2 = 1 << sum(log2dims(grid)[1:])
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
        raise VDBError(
            "the grid's transform is not linear (e.g. a frustum); only uniform linear transforms are supported"
        )
    vs = np.asarray(tr.voxelSize(), dtype=np.float64).reshape(3)
    h = float(vs[0])
    if not (np.all(np.isfinite(vs)) and h > 0 and np.allclose(vs, h, rtol=1e-9, atol=0.0)):
        raise VDBError(f"the grid's voxel size {tuple(vs.tolist())} is not uniform; FluidSurface needs cubic voxels")
    o = np.asarray(tr.indexToWorld((0.0, 0.0, 0.0)), dtype=np.float64)
    axes = np.stack([np.asarray(tr.indexToWorld(tuple(float(x) for x in e)), np.float64) - o for e in np.eye(3)])
    tol = 1e-9 * h + 1e-13 * float(np.abs(o).max())
    if not np.allclose(axes, h * np.eye(3), rtol=0.0, atol=tol):
        raise VDBError(
            "the grid's transform rotates, shears or mirrors the index space; only axis-aligned transforms are supported"
        )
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
) -> LevelSet:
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

    coords, data = collect_blocks(grid, memory_budget_bytes, destructive=True)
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
    return LevelSet(BlockGrid.from_blocks(local, data, fill=band), h, origin_index, band, stats)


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
