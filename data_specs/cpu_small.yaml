# The spec of the shipped model: the paper's composition at a size a 2-core CPU
# generates (~40 min) and trains on (~2 min an epoch) within one working session. Also adds 4 ppc (paper §3.5
# names 1, 2 and 4 ppc) so the model sees the densities it is evaluated at.
name: cpu_small
seed: 7
samples:
  train: 196608
  val: 16384
shard_size: 8192
samples_per_body: 128        # 10³ blocks drawn from one sampled body
shapes: [sphere, capped_cone, torus, capped_cylinder]
strategies:
  regular:    {weight: 1.0, ppc: {1: 0.5, 2: 0.3, 4: 0.2}}
  inverted:   {weight: 1.0, ppc: {1: 0.5, 2: 0.3, 4: 0.2}}
  thin_sheet: {weight: 1.0, ppc: {0.5: 0.6667, 1: 0.3333}}
isolated:
  fraction: 0.05
  count: [1, 6]
thin_sheet_delta: [1.0, 3.0]
