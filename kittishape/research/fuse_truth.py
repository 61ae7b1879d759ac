"""True shapes of simulated sequences, dense, for judging the products (never used to make them).

``kittishape simulate`` stores 2048 true points per track (``shapes/SSSS/TTTT.npy``), the
truth ``frames.csv``'s ``cd_gt_x1e4`` uses. Against 2048 true points even a perfect shape
scores about 3 (two independent 2048-point samples of one car), so a 16,384-point fused shape
would win by density alone. Here the same cars are rebuilt from ``scene.json`` (their seeds,
generator, dims and mesh files) and sampled densely (``n`` points, 16,384 by default), so that a
shape's CD measures its geometry; the result is cached under ``$KITTISHAPE_CACHE/truth``.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.atomic import atomic_write_bytes

DENSE = 16384
SEED_OFFSET = 7919  # a sample independent of the stored 2048 points


class DenseTruth:
    """The dense true shapes of one simulated sequence (metric object frame of each car).

    Args:
        shapes_dir: ``ROOT/training/shapes/SSSS`` (holds ``scene.json``).
    """

    def __init__(self, shapes_dir: Path, n: int = DENSE) -> None:
        self.dir = Path(shapes_dir)
        p = self.dir / "scene.json"
        if not p.is_file():
            raise UserError(f"{self.dir}: no scene.json (not a simulated sequence)")
        text = p.read_text(encoding="utf-8")
        self.scene = json.loads(text)
        self.cars = {int(c["track_id"]): c for c in self.scene["cars"]}
        self.tracker = {int(k): int(v) for k, v in self.scene.get("tracker_ids", {}).items()}
        self.n = n
        from kittishape.settings import cache_dir

        tag = hashlib.sha256((str(self.dir.resolve()) + text).encode()).hexdigest()[:16]
        self.cache = cache_dir() / "truth" / f"{tag}-{n}"

    def car_id(self, track_id: int) -> int | None:
        """The simulated car a track follows (a tracker id or a ground-truth id)."""
        if track_id in self.tracker:
            return self.tracker[track_id]
        return track_id if track_id in self.cars else None

    def is_mesh(self, track_id: int) -> bool:
        gid = self.car_id(track_id)
        return gid is not None and "mesh" in self.cars[gid]

    def points(self, track_id: int) -> np.ndarray | None:
        """(n, 3) dense true shape of the car a track follows (metres), or None."""
        gid = self.car_id(track_id)
        if gid is None:
            return None
        path = self.cache / f"{gid:04d}.npy"
        if path.is_file():
            return np.load(path)
        car = self.car(gid)
        seed = int(self.cars[gid]["shape_seed"]) + SEED_OFFSET
        if "mesh" in self.cars[gid]:
            from kittishape.datasets.meshes import outer_surface_points

            pts = outer_surface_points(car, self.n, seed=seed)
        else:
            from kittishape.sim.shapes import ground_truth_points

            pts = ground_truth_points(car, self.n, seed=seed)
        pts = pts.astype(np.float32)
        buf = io.BytesIO()
        np.save(buf, pts)
        atomic_write_bytes(path, buf.getvalue())
        return pts

    def car(self, gid: int):
        """The :class:`~kittishape.sim.shapes.CarMesh` of car ``gid``, rebuilt as simulated."""
        c = self.cars[gid]
        seed = int(c["shape_seed"])
        if "mesh" in c:
            from kittishape.datasets.meshes import mesh_car

            return mesh_car(Path(c["mesh"]), seed)
        from kittishape.sim.blocks import car_generator

        return car_generator(c.get("generator", "procedural"))[0](seed)
