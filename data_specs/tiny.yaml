# A few shards for the smoke test of the training recipe (tests/test_training.py).
name: tiny
seed: 3
samples:
  train: 1024
  val: 256
shard_size: 256
samples_per_body: 64
shapes: [sphere, torus]
strategies:
  regular:    {weight: 1.0, ppc: {2: 1.0}}
  inverted:   {weight: 0.3, ppc: {2: 1.0}}
  thin_sheet: {weight: 0.5, ppc: {1: 1.0}}
isolated:
  fraction: 0.05
  count: [1, 3]
thin_sheet_delta: [1.0, 2.0]
