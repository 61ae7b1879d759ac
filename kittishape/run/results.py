"""The results folder contract (``OUT/SSSS/``): what may be written where, and when a folder
holds a run that this one may resume.

- ``config.json`` is written first: the run's identity (:meth:`PipelineConfig.identity`, with
  the resolved paths and what identifies the data), what it resolved to and the method's own
  config. A rerun must have the same identity, or it is refused (``--overwrite`` starts again);
  a folder that is not a kittishape run is refused too, and left as it was. A folder is checked
  (:meth:`ResultsFolder.check`) before anything is written into it or removed from it.
- ``TTTT/track.json`` is written last for a tracklet and marks it finished: a rerun skips it
  unless it is damaged or its PLYs are gone (then it is removed and done again).
- ``run.json``: counts and timings of the last run (``complete: false`` and the error if it
  stopped).

Also here: finding the sequence folders of a results folder (``consistency``, ``report``).
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.atomic import atomic_write_text, remove_stale_temps
from kittishape.formats.kitti import read_text
from kittishape.tracking.tracklets import Tracklet

RESULTS_VERSION = 1  # config.json's "results_version": this folder layout (absent: 1)


@dataclass
class RunSummary:
    """What one sequence's run left in its folder: counts, timings, whether it completed."""

    out_dir: Path
    tracklets: int
    skipped_done: int
    frames_completed: int
    frames_recorded: int
    timings: dict[str, float]
    bad_scans: int = 0
    complete: bool = True


class ResultsFolder:
    """One sequence's results folder, ``out / SSSS``."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = Path(out_dir)

    def track_dir(self, t: Tracklet) -> Path:
        """``TTTT`` (and the tracklet's suffix: ``TTTT.1`` after a gap) for tracklet ``t``."""
        suffix = t.key[len(str(t.track_id)):]
        return self.out_dir / f"{t.track_id:04d}{suffix}"

    def check(self, identity: dict[str, Any], overwrite: bool) -> str:
        """Whether the folder may take this run, writing nothing: ``new`` (absent or empty),
        ``resume`` (it holds a run of this identity), ``overwrite``; else a UserError (a
        file, other settings, a damaged config.json, not a kittishape run)."""
        out = self.out_dir
        if out.exists() and not out.is_dir():
            raise UserError(f"{out} is a file, not a results folder: remove it or choose "
                            "another --out")
        if out.is_dir() and overwrite:
            return "overwrite"
        cfg_path = out / "config.json"
        ident = json.loads(json.dumps(identity))
        if cfg_path.is_file():
            try:
                old = read_run_config(cfg_path)["identity"]
            except UserError as e:
                raise UserError(f"{e}: pass --overwrite to start this sequence again, or "
                                "choose another --out") from None
            if "data" not in old:  # a run from before the data's identity was kept
                ident.pop("data", None)
            if old != ident:
                diff = [_setting_change(k, old.get(k), ident[k])
                        for k in sorted(ident) if old.get(k) != ident[k]]
                raise UserError(
                    f"{out} holds a run with other settings ({'; '.join(diff)}): "
                    "pass --overwrite or choose another --out"
                )
            return "resume"
        if out.exists() and any(out.iterdir()):
            raise UserError(f"{out} exists and is not a kittishape run: pass --overwrite")
        return "new"

    def prepare(self, identity: dict[str, Any], resolved: dict[str, Any],
                method_config: dict[str, Any], batch_size: int, overwrite: bool,
                state: str | None = None) -> None:
        """Write the run's ``config.json`` into a folder that :meth:`check` passed (``state``:
        what it said, else it is asked here); ``--overwrite`` removes what was there, a resumed
        folder loses the temporary files that killed writers left (their exact pattern: the
        folder is a run's, and we hold its lock)."""
        state = state or self.check(identity, overwrite)
        out = self.out_dir
        if state == "overwrite":
            try:
                shutil.rmtree(out)
            except OSError as e:
                raise UserError(f"cannot remove {out} for --overwrite ({e.strerror or e})"
                                ) from None
        elif state == "resume":
            remove_stale_temps(out)
        atomic_write_text(out / "config.json", json.dumps(
            {"identity": json.loads(json.dumps(identity)), "resolved": resolved,
             "method_config": method_config, "batch_size": batch_size,
             "results_version": RESULTS_VERSION}, indent=2, default=str))

    def has_config(self) -> bool:
        return (self.out_dir / "config.json").is_file()

    def finished(self, t: Tracklet, warn) -> bool:
        """True if ``t`` has a readable track.json whose PLYs exist; a damaged record is
        removed (``warn`` says so) so that the tracklet is done again."""
        p = self.track_dir(t) / "track.json"
        if not p.is_file():
            return False
        recs = read_track_json(p)
        problem = None
        if recs is None:
            problem = "is unreadable"
        else:
            missing = [r["ply"] for r in recs if r.get("status") == "ok"
                       for f in (r.get("ply"), r.get("ply_velo"))
                       if not f or not (self.out_dir / f).is_file()]
            if missing:
                problem = f"lists {len(missing)} missing PLY file(s)"
        if problem is None:
            return True
        warn(f"{p} {problem}: tracklet {t.key} is completed again")
        p.unlink(missing_ok=True)
        return False

    def write_track(self, t: Tracklet, recs: list[dict]) -> None:
        """A finished tracklet's records, in frame order (the mark that it is finished)."""
        recs.sort(key=lambda r: r["frame"])
        atomic_write_text(self.track_dir(t) / "track.json", json.dumps(recs, default=_json_num))

    def read_tracks(self, tracklets: list[Tracklet]) -> dict[str, list[dict]]:
        """Every finished tracklet's records, by tracklet key (a damaged file: UserError)."""
        by_tracklet: dict[str, list[dict]] = {}
        for t in tracklets:
            p = self.track_dir(t) / "track.json"
            if p.is_file():
                got = read_track_json(p)
                if got is None:
                    raise UserError(f"{p} is unreadable: rerun to complete tracklet {t.key} "
                                    "again")
                by_tracklet[t.key] = got
        return by_tracklet

    def write_run_json(self, info: dict[str, Any]) -> None:
        atomic_write_text(self.out_dir / "run.json", json.dumps(info, indent=2))


def read_track_json(p: Path) -> list[dict] | None:
    """A tracklet's records, or None if the file is damaged."""
    try:
        recs = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(recs, list) or not all(
            isinstance(r, dict) and {"frame", "status", "track_id", "tracklet"} <= r.keys()
            for r in recs):
        return None
    for r in recs:  # records from before the type / reason / gate columns
        r.setdefault("type", "")
        r.setdefault("reason", "")
        r.setdefault("gate", "")
        for k in ("net_x", "net_y", "net_z", "net_ry"):
            r.setdefault(k, math.nan)
    return recs


def _setting_change(key: str, was: Any, now: Any) -> str:
    """``key``, with both values where they are short (a batch size, a seed: what to pass to
    resume the old run); a long one (the weights' hash, a crop config) by its name alone, and
    the data's by what differs in it (``data.tracks``)."""
    if all(isinstance(v, (int, float, str, bool, type(None))) and len(str(v)) <= 16
           for v in (was, now)):
        return f"{key} {was} there, {now} here"
    if isinstance(was, dict) and isinstance(now, dict) and key == "data":
        return ", ".join(f"{key}.{k}" for k in sorted(set(was) | set(now))
                         if was.get(k) != now.get(k))
    return key


# identity keys and their types, where present (older runs lack some)
_TYPES: dict[str, tuple[type, ...]] = {
    "seq": (int,), "root": (str,), "split": (str,), "method": (str,),
    "tracks": (str, type(None)), "weights": (str, type(None)), "seed": (int,), "data": (dict,),
}


def read_run_config(path: Path) -> dict[str, Any]:
    """A results folder's ``config.json``, checked: its object, with ``identity`` a dict whose
    known keys have their types. One reader for every command: a damaged file that is still
    JSON (an identity that is a list, a root that is an object, an array nested 100,000 deep)
    is as unreadable as a truncated one.

    Raises:
        UserError: naming the file: unreadable, not JSON, nested too deeply, or not of the
            shape kittishape writes.
    """
    path = Path(path)
    text = read_text(path, "run config")
    try:
        cfg = json.loads(text)
    except (ValueError, RecursionError) as e:
        why = "nested too deeply" if isinstance(e, RecursionError) else "not JSON"
        raise UserError(f"{path} is unreadable ({why})") from None
    ident = cfg.get("identity") if isinstance(cfg, dict) else None
    if not isinstance(ident, dict):
        raise UserError(f"{path} is unreadable (no identity object)")
    bad = [k for k, types in _TYPES.items() if k in ident
           and (not isinstance(ident[k], types) or isinstance(ident[k], bool))]
    if bad:
        raise UserError(f"{path} is unreadable (identity {', '.join(bad)} of the wrong type)")
    return cfg


def _json_num(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    raise TypeError(type(v))


# ------------------------------------------------------------------ finished runs on disk
def sequence_dirs(rd: Path, seq: int | None) -> list[Path]:
    """The finished sequence folders of a results folder (``results/raw``) or the folder itself
    if it is one (``results/raw/0012``); ``seq`` picks one."""
    if not rd.is_dir():
        raise UserError(f"results folder not found: {rd}")
    if (rd / "frames.csv").is_file():
        return [rd]
    if seq is not None:
        sd = rd / f"{seq:04d}"
        if not (sd / "frames.csv").is_file():
            raise UserError(f"{sd}: no finished run of sequence {seq:04d}")
        return [sd]
    dirs = sorted(p for p in rd.iterdir() if (p / "frames.csv").is_file())
    if not dirs:
        raise UserError(f"{rd}: no finished kittishape run (no SSSS/frames.csv)")
    return dirs


def run_name(rd: Path, seq_dirs: list[Path], taken: dict) -> str:
    """A results folder's method (from its config.json, else the folder's name), primed until
    it is not in ``taken``."""
    cfg = seq_dirs[0] / "config.json"
    name = rd.name
    try:
        name = str(read_run_config(cfg)["identity"].get("method", name))
    except UserError:
        pass  # no or a damaged config.json: the folder's name will do
    while name in taken:
        name = f"{name}'"
    return name
