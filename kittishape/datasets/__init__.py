"""Data sources, one module each: KITTI tracking sequences (real or simulated), PCN."""

from kittishape.datasets.kitti_tracking import KittiTrackingSequence

__all__ = ["KittiTrackingSequence"]
