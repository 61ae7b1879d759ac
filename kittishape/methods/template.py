"""``template``: one fixed car (the medoid training car) scaled per axis to the tracker box.

The honest "pasted car" baseline: no learning, no memory, no alignment. The template is stored in
*unit-box coordinates* (each axis of the car's true-frame points divided by its true l, w, h, so
the car fits the box [−½, ½]³); at each frame it is scaled per axis by the tracker box's l, w, h
and divided by the box diagonal (the normalised frame). Its refined box is the tracker box.

The template is the CD-medoid of a seeded subset of the *training* split
(``kittishape make-template``): the shape with the smallest mean Chamfer distance to all others,
the distances taken in the normalised frame of an average KITTI car (unit-box points × the mean
KITTI l, w, h / its diagonal), so that length errors weigh as they do in the evaluation.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kittishape.errors import UserError
from kittishape.methods.base import Completion, CompletionMethod
from kittishape.tracking.frames import NormalisedFrame, resample

TEMPLATE_NAME = "template.npz"
FORMAT = "kittishape-template-v1"


def default_template() -> Path:
    """The template shipped in the repository's ``weights/``."""
    return Path(__file__).resolve().parents[2] / "weights" / TEMPLATE_NAME


class TemplateMethod(CompletionMethod):
    """Paste the template car into every tracker box.

    Args:
        unit_points: (M, 3) the template in unit-box coordinates.
        info: what the file says about how it was made (written beside results).
    """

    name = "template"

    def __init__(self, unit_points: np.ndarray, info: dict | None = None,
                 path: Path | None = None, n_out: int = 2048) -> None:
        self.unit = np.asarray(unit_points, np.float64)
        self.info = info or {}
        self.path = path
        self.n_out = n_out

    @classmethod
    def from_file(cls, path: Path | None = None, n_out: int = 2048) -> TemplateMethod:
        """Load a template written by :func:`save_template` (a bad file is a UserError)."""
        path = Path(path) if path else default_template()
        points, info = load_template(path)
        return cls(points, info, path, n_out)

    def config(self) -> dict[str, Any]:
        return {"method": self.name, "template": str(self.path), "n_out": self.n_out,
                "medoid_seed": self.info.get("medoid_seed"),
                "made": {k: self.info.get(k) for k in ("data", "n_candidates", "subset_seed",
                                                       "date")}}

    def new_state(self, seed: int) -> np.random.Generator:
        return np.random.default_rng(seed)  # only used when n_out differs from the template's

    def step(self, states: list[Any], frames: list[NormalisedFrame]) -> list[Completion]:
        out = []
        for rng, f in zip(states, frames):
            size = np.array([f.row.l, f.row.w, f.row.h], np.float64) / f.scale
            pts = self.unit * size
            if len(pts) != self.n_out:
                pts = resample(pts, self.n_out, rng)
            out.append(Completion(points=pts.astype(np.float32)))
        return out


# ------------------------------------------------------------------------------ file and making
def save_template(path: Path, points: np.ndarray, info: dict) -> None:
    """Write a template file atomically (npz: ``points`` (M, 3) float32 unit-box, ``info``)."""
    from kittishape.formats.atomic import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, points=np.asarray(points, np.float32),
             info=np.array(json.dumps({"format": FORMAT, **info})))
    atomic_write_bytes(Path(path), buf.getvalue())


def load_template(path: Path) -> tuple[np.ndarray, dict]:
    """(M, 3) unit-box points and the info dict of a template file."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"template file not found: {path} (make one with kittishape "
                        "make-template)")
    try:
        with np.load(path) as z:
            points = z["points"].astype(np.float64)
            info = json.loads(str(z["info"]))
    except Exception as e:  # zip / key / JSON errors all mean the same thing to the user
        raise UserError(f"{path}: not a kittishape template file ({e})") from None
    if info.get("format") != FORMAT or points.ndim != 2 or points.shape[1] != 3:
        raise UserError(f"{path}: not a kittishape template file (format "
                        f"{info.get('format')!r}, points {points.shape})")
    return points, info


def _training_shapes(data: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All training shapes of a make-data folder: gt (S, M, 3) true-normalised, dims (S, 3),
    seeds (S,)."""
    files = sorted((Path(data) / "train").glob("shard_*.npz"))
    if not files:
        raise UserError(f"no training shards in {Path(data) / 'train'}: run kittishape make-data")
    gts, dims, seeds = [], [], []
    for f in files:
        with np.load(f) as z:  # only these three arrays are read from each shard
            gts.append(z["gt"])
            dims.append(z["dims"])
            seeds.append(z["seeds"])
    return np.concatenate(gts), np.concatenate(dims), np.concatenate(seeds)


def build_template(data: Path, n_shapes: int = 256, seed: int = 0, n_select: int = 512,
                   progress=None) -> tuple[np.ndarray, dict]:
    """The CD-medoid of ``n_shapes`` training shapes drawn with ``seed`` (see module docstring).

    Args:
        n_select: points per shape used for the pairwise distances (the medoid's full ground
            truth is what is stored).
        progress: called with the number of distance rows done.

    Returns:
        (M, 3) float64 unit-box points of the medoid and the info dict.
    """
    from kittishape.ops.chamfer import chamfer_distance
    from kittishape.sim.shapes import KITTI_CAR_DIMS

    gt, dims, seeds = _training_shapes(data)
    rng = np.random.default_rng(seed)
    k = min(n_shapes, len(gt))
    if k < 2:
        raise UserError(f"{data}: a template needs at least 2 training shapes (found {len(gt)})")
    pick = np.sort(rng.choice(len(gt), k, replace=False))
    diag = np.linalg.norm(dims[pick], axis=1)
    # stored gt is true-normalised (/ diagonal): × diagonal / (l, w, h) gives unit-box coordinates
    unit = gt[pick].astype(np.float64) * diag[:, None, None] / dims[pick][:, None, :]
    mean_lwh = KITTI_CAR_DIMS["mean"][::-1]  # stored as h, w, l
    frame = unit * (mean_lwh / np.linalg.norm(mean_lwh))
    sub = np.stack([p[rng.choice(p.shape[0], min(n_select, p.shape[0]), replace=False)]
                    for p in frame])
    x = torch.as_tensor(sub, dtype=torch.float32)
    dist = np.zeros((k, k))
    with torch.no_grad():  # CD is symmetric: the upper triangle only
        for i in range(k - 1):
            rest = x[i + 1:]
            dist[i, i + 1:] = chamfer_distance(x[i:i + 1].expand(len(rest), -1, -1), rest).numpy()
            if progress:
                progress(i + 1)
    dist = dist + dist.T
    best = int(np.argmin(dist.sum(axis=1)))
    info = {"medoid_seed": int(seeds[pick[best]]), "n_candidates": k, "subset_seed": seed,
            "n_select": n_select, "data": str(data),
            "mean_cd_to_others_x1e4": float(1e4 * dist[best].sum() / (k - 1)),
            "mean_cd_all_pairs_x1e4": float(1e4 * dist.sum() / (k * (k - 1))),
            "candidate_seeds": [int(s) for s in seeds[pick]],
            "date": time.strftime("%Y-%m-%d")}
    return unit[best], info
