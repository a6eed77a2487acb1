# Spray data (issue #25): onepass_small.yaml's composition (the paper's regular, inverted and
# thin-sheet bodies, the v2 deformed, thin and sparse strategies) with the input features
# [m_c, rho_R1.5]: every sample's 16 channels are the 8 staggers' m_c, then the 8 staggers'
# absolute-density channel (o3d_fluidsurf/engine/features.py), and the 216 fine targets.
# The sparse strategy carries the spray: pairs, lines, planes and small clusters 1–5Δx apart
# and clouds of 2–8 droplets of 1–20 particles each, 1–5Δx apart (training/sparse.py), all
# with the union-of-spheres target of radius Δx; it weighs 2.0 here (0.5 in onepass_small),
# about 26 % of the bodies. Sized for the 23 GB, 2-core machine it was generated on, shared with
# other jobs (the generation and training ran at the lowest priority, autogroup nice 19, and got
# 2-15 % of a core): 16 channels are 64 KB per sample, 0.5 GB for the training split in memory;
# the member is a short fine-tuning (training/run_spray.sh). Shards are seeded by (seed, split,
# index), so a larger train count keeps these shards and adds more.
name: spray_small
one_pass: true
features: [m_c, rho_R1.5]
seed: 25
samples:
  train: 8192
  val: 2048
shard_size: 4096
samples_per_body: 48
shapes: [sphere, capped_cone, torus, capped_cylinder]
strategies:
  regular:    {weight: 1.0, ppc: {1: 0.5, 2: 0.3, 4: 0.2}}
  inverted:   {weight: 1.0, ppc: {1: 0.5, 2: 0.3, 4: 0.2}}
  thin_sheet: {weight: 1.0, ppc: {0.5: 0.6667, 1: 0.3333}}
  deformed:
    weight: 1.5
    ppc: {1: 0.5, 2: 0.3, 4: 0.2}
    bodies: {regular: 0.6, thin_sheet: 0.4}
  thin:
    weight: 0.75
    ppc: {0.5: 0.2, 1: 0.3, 2: 0.3, 4: 0.2}
    kinds: {sheet: 0.5, filament: 0.5}
    sheet_delta: [0.5, 1.0]
    filament_radius: [0.25, 1.0]
    filament_spacing: [0.5, 1.0]
    filament_centrelines: {torus: 0.5, capped_cylinder: 0.5}
    deformed: 0.5
  sparse:
    weight: 2.0
    kinds: {pair: 0.15, line: 0.2, plane: 0.2, cluster: 0.15, cloud: 0.3}
    spacing: [1.0, 5.0]
    count: [3, 8]
    jitter: 0.1
    plane_size: [3, 6]
    droplets: [2, 8]
    droplet_size: [1, 20]
    droplet_spacing: [0.7, 1.1]
deformation:
  maps: {affine: 0.4, flow: 0.6}
  affine_stretch: [1.0, 4.0]
  flow_modes: [2, 4]
  flow_wavelength: [16.0, 48.0]
  flow_time: [0.2, 1.4]
  mesh_edge: 0.25
isolated:
  fraction: 0.05
  count: [1, 6]
thin_sheet_delta: [1.0, 3.0]
