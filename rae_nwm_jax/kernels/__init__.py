"""Hand-written kernels the model can route to in place of XLA's own (see ``nn.matmul``)."""
