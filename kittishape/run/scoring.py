"""A completed frame's figures, taken as the stream writes it: CD to the true shape (simulated
data), and what the consistency and fidelity tables need (:class:`StreamConsistency`,
:class:`StreamFidelity`), kept on the frame's record so the tables need no second pass over the
PLYs. All from the float32 points the PLYs hold, as recomputing them from the files would."""

from __future__ import annotations

import numpy as np

from kittishape.metrics.consistency import StreamConsistency
from kittishape.metrics.fidelity import StreamFidelity
from kittishape.neighbours.search import Cloud, chamfer_clouds


class TrackletScores:
    """One tracklet's running figures (its frames are scored in order, on one thread).

    Args:
        gt: (M, 3) the true complete shape, metric object frame (simulated data), or None.
    """

    def __init__(self, gt: np.ndarray | None) -> None:
        self.gt = gt
        self.consistency = StreamConsistency()
        self.fidelity = StreamFidelity()

    def add(self, rec: dict, points: np.ndarray, observed: np.ndarray, output: np.ndarray,
            scale: float, track_id: int, key: str) -> None:
        """Score one completed frame onto its record.

        Args:
            points, observed: (M, 3), (K, 3) float32, the output and the observed crop as
                their PLYs hold them; output: the method's own (M, 3) output.
            scale: the box diagonal (metres) of the normalised frame.
        """
        finite = len(points) and np.isfinite(points).all()
        # one tree for the output's several queries (the PLY's float32 points are the output's
        # own unless the method gave float64)
        cloud = Cloud(points) if finite else None
        if self.gt is not None:
            out = cloud if cloud is not None and output.dtype == np.float32 else Cloud(output)
            rec["cd_gt_x1e4"] = 1e4 * chamfer_clouds(out, Cloud(self.gt / scale))
        if finite:
            cons = self.consistency
            rec[cons.KEY] = cons.add(track_id, key, int(rec["frame"]), cloud)
            self.fidelity.add(rec, observed, points, cloud)
