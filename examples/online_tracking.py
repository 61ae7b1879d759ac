"""Online use inside a tracker or SLAM loop: one call per frame, many tracks batched.

Each track keeps a `TrackState` (GRU memory + window); each frame, the crops of all live tracks
go through the network in one batch and every track gets its completed shape and a refined pose.

    python examples/online_tracking.py
"""

from __future__ import annotations

import numpy as np

from kittishape.datasets.kitti_tracking import KittiTrackingSequence
from kittishape.methods.temporal import TemporalMethod
from kittishape.sim.embedded import embedded_root
from kittishape.tracking.frames import CropConfig, normalise_frame
from kittishape.tracking.tracklets import build_tracklets


def main() -> None:
    seq = KittiTrackingSequence(embedded_root(17), "training", 17)
    tracklets = build_tracklets(seq.tracks(None), min_score=3.24)
    method = TemporalMethod.from_weights()  # the shipped weights
    states = {t.key: method.new_state(0) for t in tracklets}
    rows = {(t.key, r.frame): r for t in tracklets for r in t.rows}
    rng = np.random.default_rng(0)
    for frame in seq.scan_frames:
        scan = seq.scan(frame)[:, :3]
        live = [(key, r) for (key, f), r in rows.items() if f == frame]
        frames = [normalise_frame(scan, r, seq.calib, CropConfig(), key, rng) for key, r in live]
        frames = [f for f in frames if len(f.points)]
        if not frames:
            continue
        done = method.step([states[f.tracklet] for f in frames], frames)
        for f, c in zip(frames, done):
            velo = f.to_velo(c.to_tracker_frame())  # the shape back in the sensor frame
            angle = np.degrees(np.arccos(np.clip((np.trace(c.rotation) - 1) / 2, -1, 1)))
            print(f"frame {frame:3d} track {f.tracklet:>6s}: {f.n_observed:5d} pts in, "
                  f"{len(velo)} out, alignment {angle:4.1f} deg, centre {velo.mean(0).round(2)}")


if __name__ == "__main__":
    main()
