"""Chamfer loss: the paper's e_CD (re-exported from :mod:`kittishape.ops.chamfer`)."""

from kittishape.ops.chamfer import chamfer_distance

__all__ = ["chamfer_distance"]
