# The paper's training set (§3.4): 1.3 M training and 80 K validation samples,
# uniform over four shapes × three strategies; isolated particles on top.
name: paper
seed: 20240601
samples:
  train: 1300000
  val: 80000
shard_size: 8192
samples_per_body: 48        # 10³ blocks drawn from one sampled body
shapes: [sphere, capped_cone, torus, capped_cylinder]
strategies:                 # weight of each strategy, then ppc → fraction
  regular:    {weight: 1.0, ppc: {1: 0.6667, 2: 0.3333}}
  inverted:   {weight: 1.0, ppc: {1: 0.6667, 2: 0.3333}}
  thin_sheet: {weight: 1.0, ppc: {0.5: 0.6667, 1: 0.3333}}
isolated:
  fraction: 0.05            # of all samples
  count: [1, 6]             # particles per isolated-particle body
thin_sheet_delta: [1.0, 3.0]  # shell thickness δ, multiples of Δx
