"""The simulated car dataset: generation into shards, and the training loader.

Layout: ``ROOT/{train,val,test}/shard_KKKK.npz`` and ``ROOT/identity.json`` (the simulator
version and the generation settings: a folder made by another simulator is refused, never
topped up). Each shard holds ``SHARD`` shapes with ``gt`` (S, 2048, 3) float32, ``gt16k``
optional, and for ``lidar`` and ``depth`` the concatenated views ``<kind>_pts`` (P, 3) float16
with counts ``<kind>_n`` (S, 16); for ``lidar`` also each view's context (the road and
neighbours' returns near the box, ``lidar_ctx_pts`` / ``lidar_ctx_n``), its distance
``lidar_dist`` (m) and the share of the car its neighbours leave visible ``lidar_vis``.
Shapes are split by seed (train / val / test never share a car). Pose disturbance is drawn at
load time, independently per frame and per epoch; crops of the ``none`` and ``kitti`` models
are cut from the view with its context, as the pipeline cuts a scan.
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
from kittishape.sim.pose_error import (  # noqa: F401  (re-exported: the loader's vocabulary)
    MAX_ROT_DEG,
    MAX_TRANS,
    CropSpec,
    draw_disturbance,
    euler_to_matrix,
    observe,
    pick_model,
)
from kittishape.sim.tracker import TrackerNoise

SHARD = 64
SPLIT_BASE = {"train": 1_000_000, "val": 2_000_000, "test": 3_000_000}


def training_lidar():
    from kittishape.sim.lidar import LidarModel

    # the calibrated sensor (sim-v3); the v1-v6 weights were trained on sim-v2's parametric
    # HDL-64E with dropout 0.06 + 0.25 at 80 m, which git history keeps
    return LidarModel()


def data_identity(seed: int, dense: bool) -> dict:
    """What a make-data folder's shards depend on, beside the split sizes."""
    from kittishape.sim.lidar import SIM_VERSION

    return {"format": "kittishape-simcars", "sim_version": SIM_VERSION, "seed": int(seed),
            "shard": SHARD, "dense": bool(dense)}


def check_identity(root: Path, seed: int, dense: bool) -> None:
    """Write ``ROOT/identity.json``, or refuse a folder whose shards another simulator, seed
    or setting made (:class:`~kittishape.errors.UserError`): a rerun tops up only its own."""
    import json

    from kittishape.errors import UserError
    from kittishape.formats.atomic import atomic_write_text

    want = data_identity(seed, dense)
    path = Path(root) / "identity.json"
    if path.is_file():
        have = json.loads(path.read_text(encoding="utf-8"))
        if have != want:
            diff = ", ".join(f"{k} {have.get(k)!r} (now {v!r})" for k, v in want.items()
                             if have.get(k) != v)
            raise UserError(f"{root} was made with {diff}: use another --out")
        return
    if any(Path(root).glob("*/shard_*.npz")):
        raise UserError(f"{root} holds shards without identity.json (made before sim-v3): "
                        "use another --out")
    Path(root).mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(want, indent=2) + "\n")


def shape_seed(split: str, index: int, seed: int = 0) -> int:
    """The generator seed of shape ``index`` of a split (splits never overlap)."""
    return SPLIT_BASE[split] + 100_000 * seed + index


def make_shard(split: str, shard: int, n_shapes: int, seed: int = 0, dense: bool = False
               ) -> dict[str, np.ndarray]:
    """Generate one shard's arrays (see module docstring)."""
    from kittishape.sim.partials import depth_views, lidar_trajectory
    from kittishape.sim.shapes import generate_car, ground_truth_points

    out: dict[str, list] = {k: [] for k in ("gt", "gt16k", "dims", "seeds", "lidar_pts", "lidar_n",
                                            "depth_pts", "depth_n", "lidar_ctx_pts",
                                            "lidar_ctx_n", "lidar_dist", "lidar_vis")}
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
        traj = lidar_trajectory(car, rng, lidar=training_lidar())
        for kind, views in (("lidar", [v.points for v in traj]), ("depth", depth_views(car, rng))):
            out[f"{kind}_pts"].extend(views)
            out[f"{kind}_n"].append([len(v) for v in views])
        out["lidar_ctx_pts"].extend(v.context for v in traj)
        out["lidar_ctx_n"].append([len(v.context) for v in traj])
        out["lidar_dist"].append([v.distance for v in traj])
        out["lidar_vis"].append([v.visible for v in traj])
    arrays = {
        "gt": np.asarray(out["gt"], np.float32),
        "dims": np.asarray(out["dims"], np.float32),
        "seeds": np.asarray(out["seeds"], np.int64),
    }
    if dense:
        arrays["gt16k"] = np.asarray(out["gt16k"], np.float32)
    for kind in ("lidar", "depth", "lidar_ctx"):
        arrays[f"{kind}_pts"] = np.concatenate(out[f"{kind}_pts"]).reshape(-1, 3).astype(np.float16)
        arrays[f"{kind}_n"] = np.asarray(out[f"{kind}_n"], np.int32)
    arrays["lidar_dist"] = np.asarray(out["lidar_dist"], np.float32)
    arrays["lidar_vis"] = np.asarray(out["lidar_vis"], np.float32)
    return arrays


def write_split(root: Path, split: str, n_shapes: int, seed: int = 0, workers: int = 1,
                dense: bool = False, progress=None) -> int:
    """Generate the shards of a split that are not on disk yet (resumable). Returns shards made."""
    check_identity(root, seed, dense)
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
@functools.lru_cache(maxsize=64)
def _load_shard(path: str) -> dict[str, np.ndarray]:
    # cached: evaluation builds many datasets over the same shards (read-only afterwards)
    sh = dict(np.load(path))
    for k in ("lidar", "depth", "lidar_ctx"):
        if f"{k}_n" in sh:  # shards made before sim-v3 have no context
            sh[f"{k}_off"] = np.concatenate([[0], np.cumsum(sh[f"{k}_n"].ravel())])
    return sh


class SimCarsDataset(torch.utils.data.Dataset):
    """Sequences of ``n_frames`` partial views of simulated cars seen through erroneous boxes.

    Each item (tensors):
        partial (T, N, 3): input in the tracker box's normalised frame;
        aligned (T, N, 3): the same points in the canonical frame (the truth-aligned input);
        rot (T, 3, 3), trans (T, 3): the alignment that undoes the error,
            ``aligned = rot · partial + trans``;
        gt (2048, 3): the complete shape in the canonical frame;
        box (T, 3): the tracker box's l, w, h / its diagonal.

    Args:
        kind: ``lidar``, ``depth`` or ``mix`` (each item picks one at random).
        error: pose-error model, ``none``, ``kitti``, ``paper`` or ``mix``
            (:mod:`kittishape.sim.pose_error`; each item draws one).
        first_frames: take views 0..T-1 (evaluation) instead of a random window (training).
        disturb: False is ``error="none"`` without cropping (the undisturbed ablation).
        n_input: distinct points kept per view before lifting to ``n_points`` (Table IX).
        paper_crop: lidar views under the paper's disturbance cut by the true box with their
            context (the road, neighbours) first, as a real label box's crop is
            (:func:`kittishape.sim.pose_error.observe`); default: the whole clean view.
    """

    def __init__(self, root: Path, split: str, n_frames: int = 3, n_points: int = 2048,
                 kind: str = "mix", disturb: bool = True, first_frames: bool = False,
                 seed: int = 0, n_input: int | None = None, limit: int | None = None,
                 error: str = "paper", box_slack: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 paper_crop: bool = False) -> None:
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
        self.n_input, self.error, self.paper_crop = n_input, error, paper_crop
        self.noise = TrackerNoise(box_slack=tuple(float(x) for x in box_slack))
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.index)

    def view(self, item: int, kind: str, v: int) -> np.ndarray:
        """(k, 3) float32 view ``v`` of one shape (true normalised object frame)."""
        s, i = self.index[item]
        sh = self.shards[s]
        flat = i * sh[f"{kind}_n"].shape[1] + v
        a, b = sh[f"{kind}_off"][flat], sh[f"{kind}_off"][flat + 1]
        return sh[f"{kind}_pts"][a:b].astype(np.float32)

    def context(self, item: int, v: int) -> np.ndarray:
        """(c, 3) float32 the road and neighbours' returns near lidar view ``v`` (true
        normalised frame; empty for data made before sim-v3)."""
        s, i = self.index[item]
        sh = self.shards[s]
        if "lidar_ctx_off" not in sh:
            return np.zeros((0, 3), np.float32)
        flat = i * sh["lidar_ctx_n"].shape[1] + v
        a, b = sh["lidar_ctx_off"][flat], sh["lidar_ctx_off"][flat + 1]
        return sh["lidar_ctx_pts"][a:b].astype(np.float32)

    def gt(self, item: int) -> np.ndarray:
        s, i = self.index[item]
        return self.shards[s]["gt"][i]

    def dims(self, item: int) -> tuple[float, float, float]:
        """The true (l, w, h) of a shape, metres."""
        s, i = self.index[item]
        return tuple(float(x) for x in self.shards[s]["dims"][i])

    def observation(self, item: int):
        """The item's :class:`kittishape.sim.pose_error.Observation` (numpy, with crops)."""
        rng = np.random.default_rng([self.seed, self.epoch, item])
        kind = self.kind if self.kind != "mix" else ("lidar" if rng.random() < 0.6 else "depth")
        n_views = self.shards[self.index[item][0]][f"{kind}_n"].shape[1]
        start = 0 if self.first_frames else int(rng.integers(0, n_views - self.n_frames + 1))
        frames = range(start, start + self.n_frames)
        views = [self.view(item, kind, v) for v in frames]
        model = pick_model(self.error, rng) if self.disturb else "none"
        paper_crop = self.paper_crop and kind == "lidar"  # depth views have no context
        context = None
        if kind == "lidar" and self.disturb and (model != "paper" or paper_crop):
            context = [self.context(item, v) for v in frames]
        return observe(views, self.gt(item), self.dims(item), model, rng, self.n_points,
                       crop=CropSpec() if self.disturb else None, n_input=self.n_input,
                       noise=self.noise, context=context, paper_crop=paper_crop)

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        ob = self.observation(item)
        return {k: torch.as_tensor(getattr(ob, k), dtype=torch.float32)
                for k in ("partial", "aligned", "rot", "trans", "gt", "box")}

    def iter_batches(self, batch_size: int, shuffle: bool, rng: np.random.Generator
                     ) -> Iterator[dict[str, torch.Tensor]]:
        """Batches of stacked items (a light loader: no worker processes on 2 cores)."""
        order = rng.permutation(len(self)) if shuffle else np.arange(len(self))
        for k in range(0, len(order), batch_size):
            items = [self[int(i)] for i in order[k:k + batch_size]]
            yield {key: torch.stack([it[key] for it in items]) for key in items[0]}


def write_dataset(out: Path, counts: dict[str, int], seed: int = 0, workers: int = 1,
                  dense: bool = False, quiet: bool = False) -> int:
    """``kittishape make-data``: every split of ``counts`` (split → shapes), one progress bar
    per split; returns the shapes generated (existing shards are kept)."""
    from kittishape import progress

    total = 0
    for split, n in counts.items():
        shards = (n + SHARD - 1) // SHARD
        with progress.bar(length=shards, label=f"{split:5s}", quiet=quiet) as bar:
            made = write_split(out, split, n, seed, workers, dense, progress=lambda: bar.update(1))
        total += min(made * SHARD, n)
    return total
