"""Compiled CPU kernels (numba) and the one place that chooses which engine runs."""
