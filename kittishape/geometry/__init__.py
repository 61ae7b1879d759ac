"""Rigid geometry: KITTI boxes and their frames (:mod:`.boxes`), rotations (:mod:`.rotations`)."""
