"""The one parameters object of a reconstruction."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from o3d_fluidsurf._types import NeighborMethod, Precision, PruneMode
from o3d_fluidsurf.errors import InputError, InputTypeError

#: Default memory budget: refuse reconstructions whose grid would need more than this.
DEFAULT_MEMORY_BUDGET_BYTES = 8 * 1024**3


@dataclass(frozen=True)
class ReconstructionParams:
    """Parameters of :func:`o3d_fluidsurf.reconstruct`.

    ``Δx`` is the feature cell size (the ``voxel_size`` argument); the output spacing is
    ``h = Δx/2`` with doubling and ``h = Δx`` without.

    Attributes
    ----------
    band : float, multiple of Δx
        Half-width of the stored narrow band. Network outputs are clamped to
        ``±band·Δx``, pruned nodes get ``∓band·Δx`` and the VDB background is
        ``+band·Δx``. Must cover the trained range of the network (targets reach
        about 3.7 Δx), hence the default 4.
    doubling : bool
        Resolution doubling (docs/method.md §5): eight staggered coarse reconstructions
        interleaved into a grid of spacing Δx/2.
    prune : {"occupancy", "none"}
        ``"occupancy"`` skips nodes by counting occupied fine cells (size Δx/2) in the
        node's 16³ fine-cell window through a summed-volume table (docs/method.md §6);
        ``"none"`` runs the network on every node within reach of a particle.
    prune_inside_fraction : float, fraction of the 4096 fine cells of a window
        A node whose window has more occupied fine cells than this fraction is
        labelled inside (``-band``). The paper's 2000/4096.
    prune_feature_min : float, feature value (dimensionless); 0 disables
        With ``prune="occupancy"``, a node is also inside when every feature of its
        window widened by ``prune_margin`` is at least this (features are ≈ 1 deep in
        the fluid at any density; see :func:`o3d_fluidsurf.engine.pruning.feature_inside`).
    prune_margin : float, multiple of Δx
        Inside-pruned nodes are kept at least this far (Chebyshev) from every node that
        is inferred or outside, so pruning cannot move the surface (see
        :func:`o3d_fluidsurf.engine.pruning.label_tiles`).
    tile_nodes : int, count of coarse nodes per axis
        Edge of one inference tile; the network's dense form runs on
        ``(tile_nodes + 7)³`` cells to produce ``tile_nodes³`` nodes.
    batch_tiles : int, count
        Tiles' worth of nodes per network call (``batch_tiles · tile_nodes³``; boxes
        cropped to their nodes to infer share calls up to that many nodes), and at most
        this many boxes (tiles or regions) per call.
    neighbor_method : {"cells", "open3d", "scipy", "brute"}
        Radius search used for the particle densities ρ_p (``"cells"``: compiled cell
        list, fastest measured here; the others are checked against it in the tests).
    precision : {"auto", "float32", "bfloat16"}
        Arithmetic of the network at inference. float32 is the reference; bfloat16
        is several times faster on CPUs with AMX or AVX-512-BF16 and changes the
        accuracy figures by less than 0.01·Δx (``docs/performance.md``); "auto" picks
        bfloat16 where the hardware has it (:func:`o3d_fluidsurf.model.inference.resolve_precision`).
    memory_budget_bytes : int, bytes
        Reconstructions whose estimated peak grid memory exceeds this are refused up
        front with the estimate in the message.
    particle_aabb : ((x, y, z), (x, y, z)) or None, world units
        The particle domain ``(lower corner, upper corner)``: particles outside it
        (and non-finite ones) are dropped before anything else, their number in
        ``stats["particles_dropped"]`` (splashsurf's ``--particle-aabb-min/max``; the
        CLI's ``--particle-aabb-min/-max``). A particle on the box's boundary is kept.
        The box must have a positive extent on every axis. None: keep every particle
        (a non-finite one is then an error).
    band_skipping : bool
        With doubling, infer the coarse stagger first and skip the other seven
        staggers' nodes whose every coarse corner lies beyond ``band + L·d``
        (:mod:`o3d_fluidsurf.engine.band_skip`): they get ``±band``, as full inference
        would clamp them. In-band values and meshes agree with ``False`` (full
        inference, bit for bit the previous behaviour) to within 10⁻⁵·Δx
        (``docs/performance.md``, "Band skipping"). It saves work only where the
        network's values pass the band, i.e. with ``band`` below about 3. Ignored for
        one-pass models (:mod:`o3d_fluidsurf.engine.one_pass`), which compute a coarse
        node's eight fine values in one pass.
    band_skip_lipschitz : float, dimensionless
        The bound ``L`` on ``|φ(p) − φ(q)| / |p − q|`` the skipping assumes: the
        largest measured over neighbouring nodes on the test scenes and real frames,
        times a safety factor. Smaller skips more and relies more on the fallback check.
    """

    band: float = 4.0
    doubling: bool = True
    prune: PruneMode = "occupancy"
    prune_inside_fraction: float = 2000.0 / 4096.0
    prune_feature_min: float = 0.6
    prune_margin: float = 2.0
    tile_nodes: int = 8
    batch_tiles: int = 32
    neighbor_method: NeighborMethod = "cells"
    precision: Precision = "auto"
    memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET_BYTES
    particle_aabb: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    band_skipping: bool = True
    band_skip_lipschitz: float = 2.25

    def __post_init__(self) -> None:
        if self.particle_aabb is not None:
            if isinstance(self.particle_aabb, (str, bytes)) or len(self.particle_aabb) != 2:
                raise InputError(
                    "ReconstructionParams.particle_aabb must be (lower (x, y, z), upper (x, y, z)) or None, "
                    f"got {self.particle_aabb!r}"
                )
            lo, hi = self.particle_aabb
            box = check_aabb(lo, hi, name="ReconstructionParams.particle_aabb")
            object.__setattr__(self, "particle_aabb", box)
        for name in ("band", "prune_inside_fraction", "band_skip_lipschitz"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InputTypeError(f"ReconstructionParams.{name} must be a number, got {type(value).__name__}")
            if not math.isfinite(value) or value <= 0:
                raise InputError(f"ReconstructionParams.{name} must be a positive finite number, got {value!r}")
        if (
            isinstance(self.prune_margin, bool)
            or not isinstance(self.prune_margin, (int, float))
            or not (math.isfinite(self.prune_margin) and self.prune_margin >= 0)
        ):
            raise InputError(
                f"ReconstructionParams.prune_margin must be a finite number >= 0, got {self.prune_margin!r}"
            )
        if not (0.0 <= float(self.prune_feature_min) < 2.0):
            raise InputError(
                f"ReconstructionParams.prune_feature_min must be in [0, 2), got {self.prune_feature_min!r}"
            )
        if self.band < 1.0:
            raise InputError(f"ReconstructionParams.band is in units of voxel_size and must be >= 1, got {self.band!r}")
        if self.prune_inside_fraction > 1.0:
            raise InputError(
                f"ReconstructionParams.prune_inside_fraction must be in (0, 1], got {self.prune_inside_fraction!r}"
            )
        for name in ("tile_nodes", "batch_tiles", "memory_budget_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"ReconstructionParams.{name} must be a positive integer, got {value!r}")
        if self.tile_nodes % 8:
            raise InputError(f"ReconstructionParams.tile_nodes must be a multiple of 8, got {self.tile_nodes!r}")
        choices = {
            "prune": ("occupancy", "none"),
            "neighbor_method": ("cells", "open3d", "scipy", "brute"),
            "precision": ("auto", "float32", "bfloat16"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise InputError(f"ReconstructionParams.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("doubling", "band_skipping"):
            if not isinstance(getattr(self, name), bool):
                raise InputTypeError(f"ReconstructionParams.{name} must be a bool, got {getattr(self, name)!r}")

    def as_dict(self) -> dict[str, object]:
        """The fields as a dict (``particle_aabb`` as nested lists, JSON-ready)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        if self.particle_aabb is not None:
            out["particle_aabb"] = [list(self.particle_aabb[0]), list(self.particle_aabb[1])]
        return out


def check_aabb(
    lower: object, upper: object, *, name: str = "aabb"
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """An axis-aligned box ``(lower, upper)`` as two float triples, or raise InputError.

    Both corners must be three finite real numbers with ``lower < upper`` on every axis
    (an inverted or degenerate box is refused). ``name`` prefixes the message.
    """
    corners = []
    corner: Any
    for what, corner in (("lower", lower), ("upper", upper)):
        try:
            values = tuple(corner)
        except TypeError:
            raise InputTypeError(f"{name}: the {what} corner must be three numbers, got {corner!r}") from None
        if len(values) != 3 or any(isinstance(v, (bool, str, bytes)) for v in values):
            raise InputError(f"{name}: the {what} corner must be three numbers x y z, got {corner!r}")
        try:
            floats = tuple(float(v) for v in values)
        except (TypeError, ValueError):
            raise InputError(f"{name}: the {what} corner must be three numbers x y z, got {corner!r}") from None
        if not all(math.isfinite(v) for v in floats):
            raise InputError(f"{name}: the {what} corner must be finite, got {floats}")
        corners.append(floats)
    lo, hi = corners
    bad = [axis for axis, a, b in zip("xyz", lo, hi) if not a < b]
    if bad:
        raise InputError(
            f"{name}: the box {lo} – {hi} is inverted or empty along {', '.join(bad)}; "
            "the lower corner must be below the upper one on every axis"
        )
    return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])
