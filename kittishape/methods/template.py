"""``template``: one fixed car (the medoid training car) scaled per axis to the tracker box.

The honest "pasted car" baseline: no learning, no memory, no alignment. The template is stored in
*unit-box coordinates* (each axis of the car's true-frame points divided by its true l, w, h, so
the car fits the box [−½, ½]³); at each frame it is scaled per axis by the tracker box's l, w, h
and divided by the box diagonal (the normalised frame). Its refined box is the tracker box.

The template is the CD-medoid of a seeded subset of the *training* split, made by
``kittishape make-template`` (:mod:`kittishape.research.template`).
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from kittishape.errors import UserError
from kittishape.methods.base import Completion, CompletionMethod, MethodOptions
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
    def build(cls, o: MethodOptions) -> TemplateMethod:
        return cls.from_file(o.template, n_out=o.n_out)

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


# ---------------------------------------------------------------------------------- the file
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
