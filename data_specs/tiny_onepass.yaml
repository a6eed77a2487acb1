# A few shards of one-pass samples (issue #24: 8 staggered feature channels, 216 fine
# targets) of every strategy, for tests/test_one_pass_training.py.
name: tiny_onepass
one_pass: true
seed: 24
samples:
  train: 192
  val: 64
shard_size: 64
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
