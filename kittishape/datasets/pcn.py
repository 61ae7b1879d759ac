"""The PCN dataset, for users who own it: ``PCN/{train,val,test}/partial/<synset>/<model>/NN.pcd``
and ``PCN/<split>/complete/<synset>/<model>.pcd`` (cars: synset 02958343).

PCN clouds are in ShapeNet's canonical frame (y up, the car's length along x); they are mapped
into kittishape's object frame (x forward, y left, z up) and re-normalised by the complete shape's
bounding box (centre, then / box diagonal), as every other source is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.ply import read_pcd

CAR_SYNSET = "02958343"
# ShapeNet / PCN (x, y up, z) → kittishape (x, y left, z up): a proper rotation (det +1)
PCN_TO_OBJECT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class PCNCars:
    """Models of one PCN split and synset: complete shape and the sequence of partial views."""

    def __init__(self, root: Path, split: str = "train", synset: str = CAR_SYNSET) -> None:
        self.root, self.split, self.synset = Path(root), split, synset
        self.partial_dir = self.root / split / "partial" / synset
        self.complete_dir = self.root / split / "complete" / synset
        if not self.partial_dir.is_dir() or not self.complete_dir.is_dir():
            raise UserError(f"not a PCN tree: need {self.partial_dir} and {self.complete_dir}")
        self.models = sorted(p.name for p in self.partial_dir.iterdir()
                             if p.is_dir() and (self.complete_dir / f"{p.name}.pcd").is_file())

    def __len__(self) -> int:
        return len(self.models)

    def _frame(self, complete: np.ndarray) -> tuple[np.ndarray, float]:
        lo, hi = complete.min(0), complete.max(0)
        return (lo + hi) / 2, float(np.linalg.norm(hi - lo))

    def __getitem__(self, i: int) -> dict[str, np.ndarray | list[np.ndarray] | str]:
        """Model ``i``: ``complete`` (M, 3) and ``partials`` [(k_j, 3)], normalised object frame."""
        m = self.models[i]
        complete = read_pcd(self.complete_dir / f"{m}.pcd") @ PCN_TO_OBJECT.T
        centre, diag = self._frame(complete)
        views = sorted((self.partial_dir / m).glob("*.pcd"))
        partials = [((read_pcd(v) @ PCN_TO_OBJECT.T) - centre) / diag for v in views]
        return {"model": m, "complete": ((complete - centre) / diag).astype(np.float32),
                "partials": [p.astype(np.float32) for p in partials]}
