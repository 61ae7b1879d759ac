"""Exact nearest-neighbour search on NumPy arrays, no torch: native kernels or scipy's cKDTree."""
