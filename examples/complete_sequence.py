"""Run the completion pipeline from Python and read its results.

    python examples/complete_sequence.py [KITTI_ROOT SEQ TRACKS] [--out DIR] [--frames A:B]

Without a KITTI root it uses the embedded simulated sequence 0017 (generated on first use).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import kittishape as ks


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="*", help="KITTI_ROOT SEQ TRACKS")
    ap.add_argument("--out", type=Path, default=Path("results"), help="results folder")
    ap.add_argument("--frames", default=None, help="only frames A..B-1 (A:B)")
    args = ap.parse_args(argv)
    if len(args.data) == 3:
        root, seq, tracks = Path(args.data[0]), int(args.data[1]), args.data[2]
    else:
        root, seq, tracks = ks.embedded_root(17), 17, None
    frames = tuple(int(v) for v in args.frames.split(":")) if args.frames else None
    for method in ("temporal", "accumulate"):
        cfg = ks.PipelineConfig(seq=seq, root=str(root), tracks=tracks, method=method,
                                frames=frames, out=str(args.out / f"example_{method}"))
        summary = ks.run_sequence(cfg)
        results = ks.read_results(summary.out_dir)
        print(results.summary())
        cd_gt = results.frames.cd_gt_x1e4
        if cd_gt.notna().any():  # simulated data: accuracy against the true shape
            print(f"  CD to the true shape x1e4: {cd_gt.mean():.2f}")


if __name__ == "__main__":
    main()
