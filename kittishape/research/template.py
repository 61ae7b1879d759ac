"""Making the template car of ``--method template`` (``kittishape make-template``).

The template is the CD-medoid of a seeded subset of the *training* split: the shape with the
smallest mean Chamfer distance to all others, the distances taken in the normalised frame of an
average KITTI car (unit-box points × the mean KITTI l, w, h / its diagonal), so that length
errors weigh as they do in the evaluation. Stored in unit-box coordinates
(:func:`kittishape.methods.template.save_template`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from kittishape import progress as bars
from kittishape.errors import UserError
from kittishape.methods.template import default_template, save_template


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


def make_template(data: Path, n_shapes: int = 256, seed: int = 0, n_select: int = 512,
                  out: Path | None = None, quiet: bool = False) -> tuple[Path, dict]:
    """Build the template (:func:`build_template`, with a progress bar) and save it to ``out``
    [default: the shipped ``weights/template.npz``]; returns the file and the info."""
    out = out or default_template()
    with bars.bar(length=max(n_shapes - 1, 1), label="pairwise CD", quiet=quiet) as bar:
        done = [0]

        def progress(i: int) -> None:
            bar.update(i - done[0])
            done[0] = i

        points, info = build_template(data, n_shapes, seed, n_select, progress=progress)
    save_template(out, points, info)
    return out, info
