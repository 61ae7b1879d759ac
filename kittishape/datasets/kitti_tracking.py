"""A KITTI tracking sequence on disk: ``<root>/<split>/{velodyne/SSSS/,calib/,label_02/,oxts/}``."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.kitti import (
    Calib,
    TrackRow,
    frame_number,
    read_calib,
    read_label_02,
    read_oxts_poses,
    read_tracks,
    read_velodyne,
    velodyne_dir,
)


def check_root(root: Path, split: str) -> None:
    """UserError unless ``root`` is a folder holding ``split/``."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"KITTI root not found: {root}")
    if not (root / split).is_dir():
        raise UserError(f"no '{split}' folder under {root}")


class KittiTrackingSequence:
    """Paths and readers for one sequence in KITTI's own tracking layout.

    Args:
        root: the folder that holds ``training/`` and ``testing/``.
        split: ``training`` or ``testing``.
        seq: sequence number (17 → ``0017``).
    """

    def __init__(self, root: Path, split: str, seq: int) -> None:
        self.root, self.split, self.seq = Path(root), split, int(seq)
        self.base = self.root / split
        check_root(self.root, split)
        if not self.velodyne_dir.is_dir():
            raise UserError(f"sequence {self.name} not found: no folder {self.velodyne_dir}")
        if not self.calib_path.is_file():
            raise UserError(f"calib file not found: {self.calib_path}")

    @property
    def name(self) -> str:
        return f"{self.seq:04d}"

    @property
    def velodyne_dir(self) -> Path:
        return velodyne_dir(self.root, self.split, self.seq)

    @property
    def calib_path(self) -> Path:
        return self.base / "calib" / f"{self.name}.txt"

    @property
    def label_path(self) -> Path:
        return self.base / "label_02" / f"{self.name}.txt"

    @property
    def oxts_path(self) -> Path:
        return self.base / "oxts" / f"{self.name}.txt"

    @property
    def default_tracks(self) -> Path:
        """Where ``kittishape simulate`` puts tracker output (AB3DMOT ``data_0`` layout)."""
        return self.base / "tracker" / "data_0"

    @property
    def shapes_dir(self) -> Path:
        """Ground-truth complete shapes (simulated sequences only)."""
        return self.base / "shapes" / self.name

    @cached_property
    def calib(self) -> Calib:
        return read_calib(self.calib_path)

    @cached_property
    def scan_frames(self) -> list[int]:
        """Frame numbers that have a scan on disk, sorted (other names, such as
        ``000001 copy.bin``, are not scans and are ignored)."""
        return sorted(n for p in self.velodyne_dir.glob("[0-9]*.bin")
                      if (n := frame_number(p)) is not None)

    def scan_path(self, frame: int) -> Path:
        return self.velodyne_dir / f"{frame:06d}.bin"

    def scan(self, frame: int) -> np.ndarray:
        """(N, 4) float32 velodyne scan of one frame."""
        return read_velodyne(self.scan_path(frame))

    def tracks(self, tracks: str | Path | None) -> list[TrackRow]:
        """Track rows: ``gt`` = label_02, a path = AB3DMOT output, None = the default location."""
        if tracks is None:
            if self.default_tracks.is_dir():
                return read_tracks(self.default_tracks, self.seq)
            raise UserError(
                f"no tracks given and none at {self.default_tracks}: pass --tracks PATH or "
                "--tracks gt"
            )
        if str(tracks) == "gt":
            return read_label_02(self.label_path)
        return read_tracks(Path(tracks), self.seq)

    def tracks_source(self, tracks: str | Path | None) -> Path:
        """Where :meth:`tracks` reads them: the label file, the default folder or the path."""
        if tracks is None:
            return self.default_tracks
        return self.label_path if str(tracks) == "gt" else Path(tracks)

    def ego_poses(self) -> np.ndarray | None:
        """(F, 4, 4) velodyne poses in the first frame's velodyne frame, if oxts is present."""
        if not self.oxts_path.is_file():
            return None
        imu = read_oxts_poses(self.oxts_path)
        t_iv = self.calib.Tr_imu_velo if self.calib.Tr_imu_velo is not None else np.eye(4)
        t_vi = np.linalg.inv(t_iv)
        return np.einsum("ij,fjk,kl->fil", t_iv, imu, t_vi)

    def ground_truth_shape(self, track_id: int) -> np.ndarray | None:
        """(2048, 3) true complete shape, metric object frame (simulated data only)."""
        p = self.shapes_dir / f"{track_id:04d}.npy"
        if not p.is_file():
            return None
        try:
            shape = np.load(p, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise UserError(f"{p}: not a readable .npy ground-truth shape ({e})") from None
        if shape.ndim != 2 or shape.shape[1] != 3 or not len(shape) \
                or not np.isfinite(shape).all():
            raise UserError(f"{p}: ground-truth shape must be finite (N, 3) points")
        return shape


def check_tracks(tracks: str | Path | None) -> None:
    """UserError unless ``tracks`` (as ``--tracks``) is None, ``gt`` or an existing path."""
    if tracks is not None and str(tracks) != "gt" and not Path(tracks).exists():
        raise UserError(f"track file or folder not found: {tracks}")
