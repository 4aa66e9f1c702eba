"""Kernels behind thin autograd/dispatch wrappers; ``_torch_ref`` holds the pure-torch twin of each."""
