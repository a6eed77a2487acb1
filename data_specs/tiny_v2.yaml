# A few shards of every v2 strategy, for tests/test_training_v2.py.
name: tiny_v2
seed: 5
samples:
  train: 512
  val: 128
shard_size: 128
samples_per_body: 32
shapes: [sphere, torus, capped_cylinder, capped_cone]
strategies:
  regular:    {weight: 0.5, ppc: {2: 1.0}}
  inverted:   {weight: 0.2, ppc: {2: 1.0}}
  thin_sheet: {weight: 0.5, ppc: {1: 1.0}}
  deformed:   {weight: 1.0, ppc: {1: 0.5, 2: 0.5}, bodies: {regular: 0.5, thin_sheet: 0.5}}
  thin:       {weight: 1.0, ppc: {1: 0.5, 2: 0.5}, deformed: 0.5}
  sparse:     {weight: 1.0, spacing: [1.0, 5.0], count: [3, 6]}
deformation:
  maps: {affine: 0.5, flow: 0.5}
isolated:
  fraction: 0.05
  count: [1, 3]
thin_sheet_delta: [1.0, 2.0]
