"""Online use inside a tracker or SLAM loop: one call per frame, many tracks batched.

Each track keeps a state (the network's `TrackState`: GRU memory + window); each frame, the
crops of all live tracks go through the network in one batch and every track gets its completed
shape and a refined pose.

    python examples/online_tracking.py [KITTI_ROOT SEQ TRACKS] [--frames N]

Without a KITTI root it uses the embedded simulated sequence 0017 (generated on first use).
"""

from __future__ import annotations

import argparse

import numpy as np

import kittishape as ks


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="*", help="KITTI_ROOT SEQ TRACKS (TRACKS: a file, or gt)")
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    args = ap.parse_args(argv)
    if len(args.data) == 3:
        root, number, tracks = args.data[0], int(args.data[1]), args.data[2]
    else:
        root, number, tracks = ks.embedded_root(17), 17, None
    seq = ks.KittiTrackingSequence(root, "training", number)
    # tracker output is filtered by AB3DMOT's score threshold; ground truth has no scores
    min_score = None if tracks == "gt" else ks.AB3DMOT_CAR_THRESHOLD
    tracklets = ks.build_tracklets(seq.tracks(tracks), min_score=min_score)
    method = ks.TemporalMethod.from_weights()  # the shipped weights
    states = {t.key: method.new_state(0) for t in tracklets}
    rows = {(t.key, r.frame): r for t in tracklets for r in t.rows}
    rng = np.random.default_rng(0)
    for frame in seq.scan_frames[:args.frames]:
        scan = seq.scan(frame)[:, :3]
        live = [(key, r) for (key, f), r in rows.items() if f == frame]
        frames = [ks.normalise_frame(scan, r, seq.calib, ks.CropConfig(), key, rng)
                  for key, r in live]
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
