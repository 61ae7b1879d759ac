"""Losses, one per file: Chamfer, EMD (known correspondence), translation Huber, Laplacian."""

from kittishape.loss.chamfer import chamfer_distance
from kittishape.loss.emd import emd_corresponding
from kittishape.loss.huber import translation_huber
from kittishape.loss.laplacian import laplacian_loss

__all__ = ["chamfer_distance", "emd_corresponding", "laplacian_loss", "translation_huber"]
