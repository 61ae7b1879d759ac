"""A finished run's sequence folder as the figures read it (:class:`RunData`): frames, tables,
PLYs, and the scan and boxes of the dataset recorded in ``config.json``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd

from kittishape.errors import UserError
from kittishape.formats.kitti import TrackRow
from kittishape.formats.ply import read_ply
from kittishape.geometry.boxes import object_to_velo
from kittishape.metrics.consistency import consistency_table, read_frames
from kittishape.metrics.fidelity import alignment_of, fidelity_table, obs_name
from kittishape.run.results import read_run_config


@dataclass
class RunData:
    """One finished sequence of one run (``OUT/SSSS``), read lazily."""

    seq_dir: Path
    label: str = ""
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.seq_dir = Path(self.seq_dir)
        if not self.seq_dir.is_dir():
            raise UserError(f"results folder not found: {self.seq_dir}")
        self.frames = read_frames(self.seq_dir)  # checked: whole rows, none twice
        self.frames["tracklet"] = self.frames["tracklet"].astype(str)
        if not self.label:
            self.label = self.method

    @cached_property
    def config(self) -> dict:
        """``config.json`` (checked); {} where it is missing, or damaged (with a note)."""
        p = self.seq_dir / "config.json"
        if not p.is_file():
            return {}
        try:
            return read_run_config(p)
        except UserError as e:
            self.notes.append(f"{e}: its dataset is not known, bird's-eye views left empty")
            return {}

    @property
    def identity(self) -> dict:
        return self.config.get("identity", {})

    @property
    def method(self) -> str:
        return str(self.identity.get("method", self.seq_dir.parent.name))

    @property
    def seq_name(self) -> str:
        return self.seq_dir.name

    @cached_property
    def fidelity(self) -> pd.DataFrame:
        t, note = fidelity_table(self.seq_dir, self.frames)
        if note:
            self.notes.append(note)
        t["tracklet"] = t["tracklet"].astype(str)
        return t

    @cached_property
    def consistency(self) -> pd.DataFrame:
        p = self.seq_dir / "consistency.csv"
        t = (pd.read_csv(p, dtype={"tracklet": str}) if p.is_file()
             else consistency_table(self.seq_dir, self.frames))
        t["tracklet"] = t["tracklet"].astype(str)
        return t

    @cached_property
    def sequence(self):
        """The dataset's sequence (scans, calib, true shapes), or None with a note."""
        from kittishape.datasets.kitti_tracking import KittiTrackingSequence

        ident = self.identity
        if "root" not in ident:
            if not self.notes:  # a damaged config.json has said so
                self.notes.append(f"{self.seq_dir}: no config.json: bird's-eye views left "
                                  "empty")
            return None
        try:
            return KittiTrackingSequence(Path(ident["root"]), ident.get("split", "training"),
                                         int(ident["seq"]))
        except UserError as e:
            self.notes.append(f"{self.seq_dir}: dataset not readable ({e}): bird's-eye views "
                              "left empty")
            return None

    # ---------------------------------------------------------------------- per row
    def rows_of(self, track: str) -> pd.DataFrame:
        """Every frames.csv row of a track id (all its tracklets) or of one tracklet key."""
        f, key = self.frames, str(track)
        sel = f[f.tracklet == key]
        if sel.empty and key.isdigit():
            sel = f[f.track_id == int(key)]
        if sel.empty:
            ids = ", ".join(sorted(set(f[f.status == "ok"].tracklet)))
            raise UserError(f"{self.seq_dir}: no track {track} (completed: {ids or 'none'})")
        return sel.sort_values("frame")

    def output(self, row) -> np.ndarray:
        """(M, 3) completed shape, canonical normalised frame."""
        return read_ply(self.seq_dir / str(row.ply)).astype(np.float64)

    def output_velo(self, row) -> np.ndarray:
        return read_ply(self.seq_dir / str(row.ply_velo)).astype(np.float64)

    def observed(self, row) -> np.ndarray | None:
        """(n, 3) observed crop in the tracker box's normalised frame, or None (older run)."""
        p = self.seq_dir / obs_name(str(row.ply))
        return read_ply(p).astype(np.float64) if p.is_file() else None

    @staticmethod
    def aligned(obs: np.ndarray, row) -> np.ndarray:
        """Tracker normalised frame → canonical: R · q + t (the method's alignment)."""
        from kittishape.geometry.boxes import rotvec_to_matrix

        rv, t = alignment_of(row)
        return obs @ rotvec_to_matrix(rv).T + t

    def truth(self, row) -> np.ndarray | None:
        """(2048, 3) true shape in the normalised frame (simulated data), else None."""
        seq = self.sequence
        g = seq.ground_truth_shape(int(row.track_id)) if seq is not None else None
        return None if g is None else g / diag(row)

    def box_to_velo(self, row, refined: bool) -> np.ndarray | None:
        """(4, 4) metric object frame → velodyne of the tracker (or refined) box, or None."""
        seq = self.sequence
        if seq is None:
            return None
        if refined and not np.isfinite(row.ref_x):
            return None
        vals = (row.ref_x, row.ref_y, row.ref_z, row.ref_ry) if refined else (
            row.x, row.y, row.z, row.ry)
        length = getattr(row, "ref_l", math.nan) if refined else math.nan
        tr = TrackRow(int(row.frame), int(row.track_id), "Car", row.h, row.w,
                      length if np.isfinite(length) else row.l, *vals)
        return object_to_velo(tr, seq.calib)


def diag(row) -> float:
    """The box diagonal (metres) of a frames.csv row."""
    return math.sqrt(row.h**2 + row.w**2 + row.l**2)
