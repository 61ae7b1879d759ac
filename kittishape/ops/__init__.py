"""Tensor ops, one per file (shapes in every docstring): Chamfer, kNN, FPS, ball query, 6D."""

from kittishape.ops.ball_query import ball_query, group
from kittishape.ops.chamfer import chamfer_distance
from kittishape.ops.fps import furthest_point_sample, gather_points
from kittishape.ops.knn import knn_indices, nn_sq_dist
from kittishape.ops.rotation6d import matrix_to_rotation_6d, rotation_6d_to_matrix

__all__ = ["ball_query", "chamfer_distance", "furthest_point_sample", "gather_points", "group",
           "knn_indices", "matrix_to_rotation_6d", "nn_sq_dist", "rotation_6d_to_matrix"]
