"""The network: FluidSDFNet and its dense form, the compiled CPU head, inference, checkpoints and the shipped weights."""
