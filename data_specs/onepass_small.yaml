# One-pass data (issue #24): v2_small.yaml's composition (the paper's regular, inverted and
# thin-sheet bodies, the v2 deformed, thin and sparse strategies, isolated particles) with
# every sample's 8 staggered feature blocks (8×10³) and the 216 targets at the fine nodes
# of its 27 output nodes (training/dataset.py, _samples_from_body_one_pass). The coarse
# 1-channel variant trains on channel 0 of the same shards. Sized by memory, not by the
# generation rate: one niced core of the 2-core CPU generates it in 15-35 minutes
# (75-190 samples/s measured, depending on the load of the other core; training/MODEL_CARD.md,
# "One-pass members"), and the 8-channel trainings hold the whole training split in memory.
name: onepass_small
one_pass: true
seed: 24
samples:
  train: 143360   # ×32 KB of features: 4.7 GB in memory when an 8-channel member trains
  val: 12288
shard_size: 4096
samples_per_body: 48
shapes: [sphere, capped_cone, torus, capped_cylinder]
strategies:
  regular:    {weight: 1.0, ppc: {1: 0.5, 2: 0.3, 4: 0.2}}
  inverted:   {weight: 1.0, ppc: {1: 0.5, 2: 0.3, 4: 0.2}}
  thin_sheet: {weight: 1.0, ppc: {0.5: 0.6667, 1: 0.3333}}
  # shapes and δ = 1–3Δx shells through a random volume-preserving map (training/deform.py)
  deformed:
    weight: 1.5
    ppc: {1: 0.5, 2: 0.3, 4: 0.2}
    bodies: {regular: 0.6, thin_sheet: 0.4}
  # sheets 0.5–1Δx thick and filaments (radius from the particle count), half of them deformed
  thin:
    weight: 0.75
    ppc: {0.5: 0.2, 1: 0.3, 2: 0.3, 4: 0.2}
    kinds: {sheet: 0.5, filament: 0.5}
    sheet_delta: [0.5, 1.0]
    filament_radius: [0.25, 1.0]
    filament_spacing: [0.5, 1.0]
    filament_centrelines: {torus: 0.5, capped_cylinder: 0.5}
    deformed: 0.5
  # pairs, lines and clusters 1–5Δx apart; target: union of radius-Δx spheres
  sparse:
    weight: 0.5
    kinds: {pair: 0.4, line: 0.3, cluster: 0.3}
    spacing: [1.0, 5.0]
    count: [3, 8]
    jitter: 0.1
deformation:
  maps: {affine: 0.4, flow: 0.6}
  affine_stretch: [1.0, 4.0]     # σ_max/σ_min of A = R₁ diag(σ) R₂, det A = 1
  flow_modes: [2, 4]             # Fourier modes of the divergence-free field
  flow_wavelength: [16.0, 48.0]  # Δx
  flow_time: [0.2, 1.4]          # ‖∇u‖ ≤ 1: stretch ≤ e^T ≈ 4
  mesh_edge: 0.25                # Δx, target mesh before the map
isolated:
  fraction: 0.05
  count: [1, 6]
thin_sheet_delta: [1.0, 3.0]
