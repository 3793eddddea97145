"""Compiled loops (numba) of the algorithm's kernels, each bit for bit the numpy kernel it
stands in for: the batch engine's (``batch_kernels``) and a live tick's (``step_kernels``)."""
