"""Tensor ops, one per file (shapes in every docstring): Chamfer, kNN, FPS, ball query, 6D.

The names below are imported on first use, so that the torch-free modules (``nn_np``: the
NumPy neighbour search and ``chamfer_np`` of the result tables) load without torch.
"""

from __future__ import annotations

import importlib

_WHERE = {
    "ball_query": "ball_query", "group": "ball_query", "chamfer_distance": "chamfer",
    "furthest_point_sample": "fps", "gather_points": "fps", "knn_indices": "knn",
    "nn_sq_dist": "knn", "matrix_to_rotation_6d": "rotation6d",
    "rotation_6d_to_matrix": "rotation6d",
}
__all__ = ["ball_query", "chamfer_distance", "furthest_point_sample", "gather_points", "group",
           "knn_indices", "matrix_to_rotation_6d", "nn_sq_dist", "rotation_6d_to_matrix"]


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f"kittishape.ops.{_WHERE[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'kittishape.ops' has no attribute {name!r}")
