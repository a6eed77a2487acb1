# Model v2 (issue #16) at the paper's scale: the paper's composition (paper.yaml:
# regular, inverted and thin sheets at 2/3 1 ppc + 1/3 2 ppc, isolated particles) plus
# the strategies for stretched flows. Weights are per body; with samples_per_body 48
# every body but the smallest sparse ones gives 48 samples, so they are also the
# fractions of samples (measured in the model card). Not generated on the 2-core CPU.
name: v2
seed: 20250116
samples:
  train: 1300000
  val: 80000
shard_size: 8192
samples_per_body: 48
shapes: [sphere, capped_cone, torus, capped_cylinder]
strategies:
  regular:    {weight: 1.0, ppc: {1: 0.6667, 2: 0.3333}}
  inverted:   {weight: 1.0, ppc: {1: 0.6667, 2: 0.3333}}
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
