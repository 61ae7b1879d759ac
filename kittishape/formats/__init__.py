"""File formats, all in one place: KITTI (scans, calib, tracks, oxts), PLY / PCD point clouds."""

from kittishape.formats.kitti import (
    Calib,
    TrackRow,
    read_ab3dmot,
    read_calib,
    read_label_02,
    read_object_label,
    read_oxts_poses,
    read_tracks,
    read_velodyne,
)
from kittishape.formats.ply import read_pcd, read_ply, write_pcd, write_ply

__all__ = [
    "Calib",
    "TrackRow",
    "read_ab3dmot",
    "read_calib",
    "read_label_02",
    "read_object_label",
    "read_oxts_poses",
    "read_pcd",
    "read_ply",
    "read_tracks",
    "read_velodyne",
    "write_pcd",
    "write_ply",
]
