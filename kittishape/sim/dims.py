"""Fit of KITTI car dimensions (the source of :data:`kittishape.sim.shapes.KITTI_CAR_DIMS`)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from kittishape.formats.kitti import read_label_02


def fit_kitti_dims(label_dir: Path) -> dict[str, np.ndarray]:
    """Normal fit of per-track mean (h, w, l) over every Car of a ``label_02`` folder.

    One sample per track, not per row: a car seen in 300 frames is still one car.
    """
    per_track: dict[tuple[str, int], list] = defaultdict(list)
    for f in sorted(Path(label_dir).glob("*.txt")):
        for r in read_label_02(f):
            if r.type == "Car":
                per_track[(f.stem, r.track_id)].append((r.h, r.w, r.l))
    m = np.array([np.mean(v, axis=0) for v in per_track.values()])
    return {"tracks": len(m), "mean": m.mean(0), "std": m.std(0), "corr": np.corrcoef(m.T),
            "p01": np.percentile(m, 1, axis=0), "p99": np.percentile(m, 99, axis=0)}
