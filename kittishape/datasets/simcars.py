"""The simulated car dataset: generation into shards, and the training loader.

Layout: ``ROOT/{train,val,test}/shard_KKKK.npz``; each shard holds ``SHARD`` shapes with
``gt`` (S, 2048, 3) float32, ``gt16k`` optional, and for ``lidar`` and ``depth`` the concatenated
views ``<kind>_pts`` (P, 3) float16 with counts ``<kind>_n`` (S, 16). Shapes are split by seed
(train / val / test never share a car). Pose disturbance is drawn at load time, independently
per frame and per epoch.
"""

from __future__ import annotations

import functools
import io
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from kittishape.formats.atomic import atomic_write_bytes
from kittishape.frames import resample

SHARD = 64
SPLIT_BASE = {"train": 1_000_000, "val": 2_000_000, "test": 3_000_000}
MAX_ROT_DEG = 20.0
MAX_TRANS = 0.1


def _training_lidar():
    from kittishape.sim.lidar import LidarModel

    # the settings the shipped weights were trained with (more dropout than the sequence
    # simulator's KITTI-calibrated defaults: sparser, harder training partials); pinned so that
    # make-data regenerates the same data
    return LidarModel(dropout=0.06, far_dropout=0.25)


def shape_seed(split: str, index: int, seed: int = 0) -> int:
    """The generator seed of shape ``index`` of a split (splits never overlap)."""
    return SPLIT_BASE[split] + 100_000 * seed + index


def make_shard(split: str, shard: int, n_shapes: int, seed: int = 0, dense: bool = False
               ) -> dict[str, np.ndarray]:
    """Generate one shard's arrays (see module docstring)."""
    from kittishape.sim.partials import depth_views, lidar_views
    from kittishape.sim.shapes import generate_car, ground_truth_points

    out: dict[str, list] = {k: [] for k in ("gt", "gt16k", "dims", "seeds", "lidar_pts", "lidar_n",
                                            "depth_pts", "depth_n")}
    for i in range(n_shapes):
        s = shape_seed(split, shard * SHARD + i, seed)
        car = generate_car(s)
        diag = math.sqrt(sum(d * d for d in car.dims))
        rng = np.random.default_rng(s)
        out["gt"].append(ground_truth_points(car, 2048, seed=s) / diag)
        if dense:
            out["gt16k"].append(ground_truth_points(car, 16384, seed=s + 1) / diag)
        out["dims"].append(car.dims)
        out["seeds"].append(s)
        lidar = lidar_views(car, rng, lidar=_training_lidar())
        for kind, views in (("lidar", lidar), ("depth", depth_views(car, rng))):
            out[f"{kind}_pts"].extend(views)
            out[f"{kind}_n"].append([len(v) for v in views])
    arrays = {
        "gt": np.asarray(out["gt"], np.float32),
        "dims": np.asarray(out["dims"], np.float32),
        "seeds": np.asarray(out["seeds"], np.int64),
    }
    if dense:
        arrays["gt16k"] = np.asarray(out["gt16k"], np.float32)
    for kind in ("lidar", "depth"):
        arrays[f"{kind}_pts"] = np.concatenate(out[f"{kind}_pts"]).astype(np.float16)
        arrays[f"{kind}_n"] = np.asarray(out[f"{kind}_n"], np.int32)
    return arrays


def write_split(root: Path, split: str, n_shapes: int, seed: int = 0, workers: int = 1,
                dense: bool = False, progress=None) -> int:
    """Generate the shards of a split that are not on disk yet (resumable). Returns shards made."""
    root = Path(root) / split
    root.mkdir(parents=True, exist_ok=True)
    jobs = []
    for k in range((n_shapes + SHARD - 1) // SHARD):
        if not (root / f"shard_{k:04d}.npz").is_file():
            jobs.append((split, k, min(SHARD, n_shapes - k * SHARD), seed, dense, str(root)))
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for _ in pool.imap_unordered(_shard_job, jobs):
                if progress:
                    progress()
    else:
        for j in jobs:
            _shard_job(j)
            if progress:
                progress()
    return len(jobs)


def _shard_job(job: tuple) -> None:
    split, k, n, seed, dense, root = job
    arrays = make_shard(split, k, n, seed, dense)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(Path(root) / f"shard_{k:04d}.npz", buf.getvalue())


# ---------------------------------------------------------------------------------------- loading
def euler_to_matrix(angles: np.ndarray) -> np.ndarray:
    """(..., 3) rotations about x, y, z (radians) → (..., 3, 3) R = Rz · Ry · Rx."""
    a, b, c = angles[..., 0], angles[..., 1], angles[..., 2]
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    one, zero = np.ones_like(a), np.zeros_like(a)
    rx = np.stack([one, zero, zero, zero, ca, -sa, zero, sa, ca], -1).reshape(*a.shape, 3, 3)
    ry = np.stack([cb, zero, sb, zero, one, zero, -sb, zero, cb], -1).reshape(*a.shape, 3, 3)
    rz = np.stack([cc, -sc, zero, sc, cc, zero, zero, zero, one], -1).reshape(*a.shape, 3, 3)
    return rz @ ry @ rx


def draw_disturbance(rng: np.random.Generator, n: int, max_deg: float = MAX_ROT_DEG,
                     max_t: float = MAX_TRANS) -> tuple[np.ndarray, np.ndarray]:
    """n independent pose disturbances: (n, 3, 3) rotations, (n, 3) translations.

    Angles about each axis uniform in [−max_deg, max_deg], translation uniform in [−max_t, max_t].
    """
    ang = np.radians(rng.uniform(-max_deg, max_deg, (n, 3)))
    return euler_to_matrix(ang), rng.uniform(-max_t, max_t, (n, 3))


@functools.lru_cache(maxsize=64)
def _load_shard(path: str) -> dict[str, np.ndarray]:
    # cached: evaluation builds many datasets over the same shards (read-only afterwards)
    sh = dict(np.load(path))
    for k in ("lidar", "depth"):
        sh[f"{k}_off"] = np.concatenate([[0], np.cumsum(sh[f"{k}_n"].ravel())])
    return sh


class SimCarsDataset(torch.utils.data.Dataset):
    """Sequences of ``n_frames`` disturbed partial views of simulated cars.

    Each item (tensors):
        partial (T, N, 3): disturbed input, ``partial = R_e · aligned + t_e``;
        aligned (T, N, 3): the same points undisturbed (the ground-truth-aligned input);
        rot (T, 3, 3), trans (T, 3): the alignment that undoes the disturbance,
            ``aligned = rot · partial + trans``;
        gt (2048, 3): the complete shape.

    Args:
        kind: ``lidar``, ``depth`` or ``mix`` (each item picks one at random).
        first_frames: take views 0..T-1 (evaluation) instead of a random window (training).
        disturb: apply the pose disturbance (False: rot = I, trans = 0).
        n_input: distinct points kept per view before lifting to ``n_points`` (Table IX).
    """

    def __init__(self, root: Path, split: str, n_frames: int = 3, n_points: int = 2048,
                 kind: str = "mix", disturb: bool = True, first_frames: bool = False,
                 seed: int = 0, n_input: int | None = None, limit: int | None = None) -> None:
        files = sorted((Path(root) / split).glob("shard_*.npz"))
        if not files:
            from kittishape.errors import UserError

            raise UserError(f"no shards in {Path(root) / split}: run kittishape make-data")
        if limit is not None:  # shards hold SHARD shapes: load only what the limit needs
            files = files[: (limit + SHARD - 1) // SHARD]
        self.shards = [_load_shard(str(f)) for f in files]
        self.index = [(s, i) for s, sh in enumerate(self.shards) for i in range(len(sh["gt"]))]
        if limit is not None:
            self.index = self.index[:limit]
        self.n_frames, self.n_points, self.kind = n_frames, n_points, kind
        self.disturb, self.first_frames, self.seed = disturb, first_frames, seed
        self.n_input = n_input
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.index)

    def view(self, item: int, kind: str, v: int) -> np.ndarray:
        """(k, 3) float32 view ``v`` of one shape (normalised object frame, undisturbed)."""
        s, i = self.index[item]
        sh = self.shards[s]
        flat = i * sh[f"{kind}_n"].shape[1] + v
        a, b = sh[f"{kind}_off"][flat], sh[f"{kind}_off"][flat + 1]
        return sh[f"{kind}_pts"][a:b].astype(np.float32)

    def gt(self, item: int) -> np.ndarray:
        s, i = self.index[item]
        return self.shards[s]["gt"][i]

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, item])
        kind = self.kind if self.kind != "mix" else ("lidar" if rng.random() < 0.6 else "depth")
        n_views = self.shards[self.index[item][0]][f"{kind}_n"].shape[1]
        start = 0 if self.first_frames else int(rng.integers(0, n_views - self.n_frames + 1))
        aligned = []
        for v in range(start, start + self.n_frames):
            pts = self.view(item, kind, v)
            if self.n_input is not None and len(pts) > self.n_input:
                pts = pts[rng.choice(len(pts), self.n_input, replace=False)]
            aligned.append(resample(pts, self.n_points, rng))
        aligned = np.stack(aligned)
        if self.disturb:
            r_e, t_e = draw_disturbance(rng, self.n_frames)
        else:
            r_e, t_e = np.tile(np.eye(3), (self.n_frames, 1, 1)), np.zeros((self.n_frames, 3))
        partial = np.einsum("tij,tnj->tni", r_e, aligned) + t_e[:, None]
        rot = np.transpose(r_e, (0, 2, 1))
        trans = -np.einsum("tij,tj->ti", rot, t_e)
        return {
            "partial": torch.as_tensor(partial, dtype=torch.float32),
            "aligned": torch.as_tensor(aligned, dtype=torch.float32),
            "rot": torch.as_tensor(rot, dtype=torch.float32),
            "trans": torch.as_tensor(trans, dtype=torch.float32),
            "gt": torch.as_tensor(self.gt(item), dtype=torch.float32),
        }

    def iter_batches(self, batch_size: int, shuffle: bool, rng: np.random.Generator
                     ) -> Iterator[dict[str, torch.Tensor]]:
        """Batches of stacked items (a light loader: no worker processes on 2 cores)."""
        order = rng.permutation(len(self)) if shuffle else np.arange(len(self))
        for k in range(0, len(order), batch_size):
            items = [self[int(i)] for i in order[k:k + batch_size]]
            yield {key: torch.stack([it[key] for it in items]) for key in items[0]}
