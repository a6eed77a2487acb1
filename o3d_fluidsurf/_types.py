"""Every user-facing choice, as ``Literal`` types in one place."""

from __future__ import annotations

from typing import Literal

#: Where the network runs. ``"auto"`` picks CUDA when present, else the CPU.
Device = Literal["auto", "cpu", "cuda"]

#: Neighbour search for particle densities: ``"cells"`` a compiled cell list,
#: ``"open3d"`` ``o3d.core.nns``, ``"scipy"`` ``cKDTree``, ``"brute"`` the O(N²) reference.
NeighborMethod = Literal["cells", "open3d", "scipy", "brute"]

#: Pruning rule: ``"occupancy"`` is the paper's summed-volume count of occupied fine
#: cells, ``"none"`` infers every node that may lie in the band.
PruneMode = Literal["occupancy", "none"]

#: Network arithmetic during inference. ``"float32"`` is the reference; ``"bfloat16"``
#: runs the convolutions in bfloat16 (AMX / AVX-512-BF16 on CPUs that have them);
#: ``"auto"`` picks bfloat16 where the hardware computes it natively, else float32.
Precision = Literal["auto", "float32", "bfloat16"]

#: Mesh file formats the CLI writes.
MeshFormat = Literal["ply", "obj"]

#: Smoothing of ``MeshOptions.smooth_iters``: ``"field"`` volume-preserving mean-curvature
#: flow of φ on the narrow band before marching cubes (cannot fold the mesh),
#: ``"taubin"`` Open3D's Taubin mesh filter, ``"laplacian"`` a guarded Laplacian mesh filter.
SmoothMethod = Literal["field", "taubin", "laplacian"]
