"""Run the completion pipeline from Python and read its results.

    python examples/complete_sequence.py [KITTI_ROOT SEQ TRACKS]

Without arguments it uses the embedded simulated sequence 0017 (generated on first use).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

from kittishape.metrics.consistency import format_summary, summarise
from kittishape.run.pipeline import CompletionPipeline, PipelineConfig
from kittishape.sim.embedded import embedded_root


def main() -> None:
    if len(sys.argv) == 4:
        root, seq, tracks = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    else:
        root, seq, tracks = embedded_root(17), 17, None
    for method in ("temporal", "accumulate"):
        cfg = PipelineConfig(seq=seq, root=str(root), tracks=tracks, method=method,
                             out=f"results/example_{method}")
        summary = CompletionPipeline(cfg, quiet=True).run()
        frames = pd.read_csv(summary.out_dir / "frames.csv")
        cons = pd.read_csv(summary.out_dir / "consistency.csv")
        print(format_summary(summarise({method: cons})))
        if frames.cd_gt_x1e4.notna().any():  # simulated data: accuracy against the true shape
            print(f"  CD to the true shape x1e4: {frames.cd_gt_x1e4.mean():.2f}")


if __name__ == "__main__":
    main()
