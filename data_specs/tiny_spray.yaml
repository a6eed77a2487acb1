# A few shards of spray samples (issue #25: 16 channels, m_c and rho_R1.5 of the 8 staggers;
# 216 fine targets; the spray kinds of the sparse strategy), for tests/test_spray_training.py.
name: tiny_spray
one_pass: true
features: [m_c, rho_R1.5]
seed: 25
samples:
  train: 128
  val: 64
shard_size: 64
samples_per_body: 32
shapes: [sphere, torus]
strategies:
  regular:    {weight: 0.5, ppc: {2: 1.0}}
  thin_sheet: {weight: 0.3, ppc: {1: 1.0}}
  sparse:     {weight: 1.0, kinds: {plane: 0.5, cloud: 0.5}, spacing: [1.0, 5.0], count: [3, 6]}
isolated:
  fraction: 0.05
  count: [1, 3]
thin_sheet_delta: [1.0, 2.0]
