"""What a run is: its settings (:class:`PipelineConfig`), their identity in the results folder,
the weights they resolve to, and the method they build."""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kittishape.datasets.kitti_tracking import KittiTrackingSequence
from kittishape.errors import UserError
from kittishape.formats.kitti import TrackRow
from kittishape.methods import CompletionMethod, capabilities, make_method, method_class
from kittishape.methods import with_capability as _with
from kittishape.tracking.extent import ExtentConfig
from kittishape.tracking.frames import CropConfig

AB3DMOT_CAR_THRESHOLD = 3.24  # AB3DMOT's own Car score threshold (PointRCNN detections)


@dataclass
class PipelineConfig:
    """Everything that determines a run's outputs (written to ``config.json``)."""

    seq: int
    root: str
    split: str = "training"
    tracks: str | None = None  # None: <root>/<split>/tracker/data_0; "gt": label_02
    out: str = "results"
    method: str = "temporal"
    weights: str | None = None  # None: the default weights (resolved: see resolve_weights)
    batch_size: int = 2
    min_score: float | None = None  # None: AB3DMOT's 3.24 for tracker files, none for gt
    frames: tuple[int, int] | None = None
    seed: int = 0
    classes: tuple[str, ...] = ("Car",)
    max_gap: int = 5
    n_out: int = 2048
    precision: str = "fp32"
    offline: bool = False  # every frame's output draws on the whole tracklet (two passes)
    pose_refine: bool = True  # temporal: ICP of each crop onto its coarse completion
    pose_gate: bool = True  # temporal: the refined box moved from the tracker's as far as the
    # evidence allows (kittishape.methods.pose_gate; offline: the tracklet smoothed)
    crop: CropConfig = field(default_factory=CropConfig)
    # each refined box's ends moved out to the scan's points along its heading, its length the
    # tracklet's (kittishape.tracking.extent); None: the tracker's length, the alignment's centre
    extent: ExtentConfig | None = field(default_factory=ExtentConfig)

    def identity(self, weights_sha256: str | None = None) -> dict[str, Any]:
        """The settings two runs into the same folder must share.

        ``weights`` is the SHA-256 of the weights file that ran (a network's only: the
        content, so a moved file still matches and a changed ``$KITTISHAPE_WEIGHTS`` does not);
        ``precision`` and ``batch_size`` count for a network only (batches run at a fixed
        row count, so outputs are bit-exact for a given batch size whatever the batch-mates;
        another batch size moves them by ~1e-7), ``pose_refine`` for a method that has it,
        ``pose_gate`` where the pose refinement runs. ``root`` and ``tracks`` are resolved
        (absolute, links followed); the pipeline adds ``data``, what identifies the data there
        (:func:`data_identity`).
        """
        caps = capabilities(self.method)
        d = asdict(self)
        d.pop("out")
        if not caps.network:  # the batch size changes the network's rounding, nothing else's
            d.pop("batch_size")
        d["weights"] = weights_sha256 if caps.network else None
        d["precision"] = self.precision if caps.network else None
        d["pose_refine"] = self.pose_refine if caps.pose_refine else None
        d["pose_gate"] = self.pose_gate if caps.pose_refine and self.pose_refine else None
        d["frames"] = list(d["frames"]) if d["frames"] else None
        d["classes"] = list(d["classes"])
        # where the data is, resolved: the same relative paths typed elsewhere are other data
        d["root"] = str(Path(self.root).resolve())
        if self.tracks is not None and str(self.tracks) != "gt":
            d["tracks"] = str(Path(self.tracks).resolve())
        return d

    def min_score_for_tracks(self) -> float | None:
        """The score filter that applies: :attr:`min_score`, else AB3DMOT's Car threshold for
        tracker output and none for ``gt``."""
        if self.min_score is None and str(self.tracks) != "gt":
            return AB3DMOT_CAR_THRESHOLD
        return self.min_score


def resolve_weights(cfg: PipelineConfig) -> tuple[Path | None, str | None]:
    """The weights file a network's run uses (absolute) and its SHA-256; (None, None) for a
    method without a network."""
    if not capabilities(cfg.method).network:
        return None, None
    path = (Path(cfg.weights) if cfg.weights else method_class(cfg.method).default_weights())
    path = path.absolute()
    return path, file_sha256(path)


def file_sha256(path: Path) -> str | None:
    """SHA-256 of a file; None if it cannot be read (loading it will say why)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError:
        return None
    return h.hexdigest()


def load_method(cfg: PipelineConfig) -> CompletionMethod:
    """Build the run's method (a network loads its weights)."""
    w, _ = resolve_weights(cfg)
    method = make_method(cfg.method, cfg.n_out, w, cfg.precision, batch_size=cfg.batch_size,
                         pose_refine=cfg.pose_refine, pose_gate=cfg.pose_gate,
                         offline=cfg.offline)
    if cfg.offline and not method.capabilities.offline:
        raise UserError(f"--offline: method '{cfg.method}' has no offline mode "
                        f"({' and '.join(_with('offline'))} have)")
    return method


def resolved(cfg: PipelineConfig) -> dict[str, Any]:
    """What the settings resolved to, for ``config.json``: the weights file and its SHA-256,
    the precision (a network's), the input points."""
    weights, sha = resolve_weights(cfg)
    return {"weights": str(weights) if weights else None, "weights_sha256": sha,
            "precision": cfg.precision if capabilities(cfg.method).network else None,
            "n_points": cfg.crop.n_points}


def rows_digest(rows: list[TrackRow]) -> str:
    """SHA-256 of track rows as read (every value, exactly)."""
    return hashlib.sha256("\n".join(map(repr, rows)).encode()).hexdigest()


def data_identity(seq: KittiTrackingSequence, tracks_sha256: str) -> dict[str, str | None]:
    """What identifies a sequence's data in a run's identity: digests of the calib's matrices,
    of the track rows read (:func:`rows_digest`), of the scans' names and sizes (their bytes
    would cost a run's worth of reading) and of the oxts file, where there is one."""
    c = seq.calib
    mats = [c.P2, c.R_rect, c.Tr_velo_cam] + ([c.Tr_imu_velo] if c.Tr_imu_velo is not None
                                                else [])
    scans = hashlib.sha256()
    for f in seq.scan_frames:
        scans.update(f"{f} {seq.scan_path(f).stat().st_size}\n".encode())
    return {"calib": hashlib.sha256(b"".join(np.ascontiguousarray(m, "<f8").tobytes()
                                             for m in mats)).hexdigest(),
            "tracks": tracks_sha256, "scans": scans.hexdigest(),
            "oxts": file_sha256(seq.oxts_path) if seq.oxts_path.is_file() else None}
