"""File formats, all in one place: KITTI (scans, calib, tracks, oxts), PLY / PCD point clouds, and
the results tables (CSV, :mod:`kittishape.formats.table`)."""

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
from kittishape.formats.table import read_rows, to_csv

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
    "read_rows",
    "read_tracks",
    "read_velodyne",
    "to_csv",
    "write_pcd",
    "write_ply",
]
