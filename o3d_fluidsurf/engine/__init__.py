"""The reconstruction: stage order and timings, pruning, neighbours, features, job planning, the network stage, assembly."""
