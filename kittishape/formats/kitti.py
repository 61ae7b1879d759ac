"""KITTI file formats: velodyne scans, calibration, tracking labels, AB3DMOT results, oxts.

Every reader raises :class:`~kittishape.errors.UserError` naming the file (and line) on bad input,
so the CLI can report it in one line. Geometry conventions (KITTI devkit):

- label / track ``location`` is the bottom centre of the box in rectified camera coordinates
  (x right, y down, z forward), ``rotation_y`` the yaw about the camera y axis;
- ``X_rect = R_rect · Tr_velo_cam · X_velo`` (homogeneous), so velodyne = that chain inverted.

pykitti is not used: 0.3.1 imports cv2 without declaring it, and its tracking loader relies on
pandas APIs removed in 2.0 (see docs/design.md).
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from kittishape.errors import BadScanError, UserError
from kittishape.formats.files import NotReadableError, open_regular, read_regular

__all__ = [
    "Calib",
    "TrackRow",
    "format_track_line",
    "frame_number",
    "read_ab3dmot",
    "read_calib",
    "read_label_02",
    "read_object_label",
    "read_oxts_poses",
    "read_text",
    "read_tracks",
    "read_velodyne",
    "write_velodyne",
]


# ------------------------------------------------------------------------------------ file names
_FRAME_NAME = re.compile(r"[0-9]{1,9}")
MAX_COORD = 1e4  # metres: a scan point or box further than 10 km is corrupt data, not a car
MAX_DIM = 100.0  # metres: the largest box side accepted
MAX_SCAN_BYTES = 16 * 2**24  # 16.8 M points (an HDL-64E scan holds ~0.12 M): a larger file is
# not a scan, and is refused before it is allocated
MAX_TEXT_BYTES = 2**28  # calib, tracks, oxts: real ones are kilobytes to megabytes


def velodyne_dir(root: Path, split: str, seq: int | None = None) -> Path:
    """``<root>/<split>/velodyne``, or with ``seq`` its ``SSSS/`` folder (KITTI's layout)."""
    base = Path(root) / split / "velodyne"
    return base if seq is None else base / f"{seq:04d}"


def frame_number(path: Path) -> int | None:
    """The frame number of ``FFFFFF.bin`` / ``FFFFFF.txt``; None for any other name
    (``000001 copy.bin``, ``1e3.txt``), which the folder readers ignore."""
    stem = Path(path).stem
    return int(stem) if _FRAME_NAME.fullmatch(stem) else None


def read_text(path: Path, what: str) -> str:
    """The UTF-8 text of a file, or a :class:`UserError` naming it (unreadable, not a regular
    file, larger than :data:`MAX_TEXT_BYTES`, not UTF-8)."""
    path = Path(path)
    try:
        data = read_regular(path, MAX_TEXT_BYTES)
    except OSError as e:
        raise UserError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    except NotReadableError as e:
        raise UserError(f"{path}: cannot read the {what} ({e.reason})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise UserError(f"{path}: not a text {what} (invalid UTF-8 at byte {e.start})") from None


def _float(s: str) -> float:
    return float(s)  # ValueError on anything but a number; 'nan' / 'inf' are checked by callers


def _int(s: str) -> int:
    """An integer written as ``12`` or ``12.0``; ValueError otherwise (also for inf / nan)."""
    try:
        return int(s)
    except ValueError:
        f = float(s)
        if not f.is_integer():
            raise ValueError(s) from None
        return int(f)


# --------------------------------------------------------------------------------------- velodyne
def read_velodyne(path: Path) -> np.ndarray:
    """Read a KITTI velodyne scan.

    Returns:
        (N, 4) float32: x, y, z in metres (velodyne frame), reflectance in [0, 1].

    Raises:
        BadScanError (a :class:`UserError`): missing, unreadable, not a regular file (a FIFO
        would block), larger than :data:`MAX_SCAN_BYTES`, empty, size not a multiple of 16
        (truncated), or coordinates that are not finite numbers within 10 km.
    """
    path = Path(path)
    size, scan = 0, None
    try:
        fd, size = open_regular(path, MAX_SCAN_BYTES)
        with open(fd, "rb", buffering=0) as f:
            if size and size % 16 == 0:  # read straight into the array: no bytes object
                scan = np.empty((size // 16, 4), "<f4")
                size = f.readinto(memoryview(scan).cast("B"))
    except FileNotFoundError:
        raise BadScanError(path, "velodyne scan not found") from None
    except OSError as e:
        raise BadScanError(path, f"cannot read the scan ({e.strerror or e})") from None
    except NotReadableError as e:
        raise BadScanError(path, e.reason) from None
    if not size:
        raise BadScanError(path, "empty scan file (0 B)")
    if scan is None or size != 16 * len(scan):
        raise BadScanError(path, f"size {size} B is not a multiple of 16 "
                                 "(truncated? N x 4 float32 expected)")
    xyz = scan[:, :3]
    # the common case in two contiguous reductions over all four columns (NaN propagates and
    # fails them); only a scan that fails them has its coordinates looked at one by one
    if not (scan.max() <= MAX_COORD and scan.min() >= -MAX_COORD):
        bad = ~(np.abs(xyz) <= MAX_COORD).all(axis=1)  # non-finite or too far
        if not bad.any():  # it was the reflectance
            return scan
        raise BadScanError(path, f"{int(bad.sum())} of {len(scan)} points have non-finite or "
                            f"implausible coordinates (beyond {MAX_COORD:.0f} m): corrupt")
    return scan


def write_velodyne(path: Path, points: np.ndarray) -> None:
    """Write an (N, 4) float32 scan in KITTI's binary layout, atomically."""
    from kittishape.formats.atomic import atomic_write_bytes

    atomic_write_bytes(Path(path), np.ascontiguousarray(points, dtype=np.float32).tobytes())


# ------------------------------------------------------------------------------------------ calib
_CALIB_KEYS = {
    "R_rect": "R_rect",
    "R0_rect": "R_rect",
    "Tr_velo_cam": "Tr_velo_cam",
    "Tr_velo_to_cam": "Tr_velo_cam",
    "Tr_imu_velo": "Tr_imu_velo",
    "Tr_imu_to_velo": "Tr_imu_velo",
}


@dataclass(frozen=True)
class Calib:
    """Camera ↔ velodyne calibration of one sequence (all 4×4 homogeneous, float64)."""

    P2: np.ndarray  # (3, 4) left colour camera projection
    R_rect: np.ndarray  # (4, 4) rectifying rotation
    Tr_velo_cam: np.ndarray  # (4, 4) velodyne → (unrectified) camera 0
    Tr_imu_velo: np.ndarray | None = None  # (4, 4) imu → velodyne

    # computed once (every box of a sequence takes them), read-only so that no caller can
    # change them for the others
    @functools.cached_property
    def velo_to_rect(self) -> np.ndarray:
        """(4, 4) velodyne → rectified camera."""
        return _frozen(self.R_rect @ self.Tr_velo_cam)

    @functools.cached_property
    def rect_to_velo(self) -> np.ndarray:
        """(4, 4) rectified camera → velodyne."""
        return _frozen(np.linalg.inv(self.velo_to_rect))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _homog(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def read_calib(path: Path) -> Calib:
    """Read a tracking (or object) calib file in either key style.

    Accepts the devkit style (``R_rect``, ``Tr_velo_cam`` without colons) and the object-benchmark
    style used by AB3DMOT (``R0_rect:``, ``Tr_velo_to_cam:``).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"calib file not found: {path}")
    values: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(read_text(path, "calib file").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        key = parts[0].rstrip(":")
        try:
            nums = np.array([_float(v) for v in parts[1:]], dtype=np.float64)
        except ValueError:
            raise UserError(f"{path}:{lineno}: non-numeric calib values for {key}") from None
        values[_CALIB_KEYS.get(key, key)] = nums
    for need, n in (("R_rect", 9), ("Tr_velo_cam", 12), ("P2", 12), ("Tr_imu_velo", 12)):
        if need not in values:
            if need in ("P2", "Tr_imu_velo"):  # optional
                continue
            raise UserError(f"{path}: no {need} (or its object-style alias) in calib file")
        if values[need].size != n:
            raise UserError(f"{path}: {need} has {values[need].size} values, expected {n}")
        if not np.isfinite(values[need]).all():
            raise UserError(f"{path}: {need} holds NaN or infinite values")
    imu = values.get("Tr_imu_velo")
    calib = Calib(
        P2=values.get("P2", np.zeros(12)).reshape(3, 4),
        R_rect=_homog(values["R_rect"].reshape(3, 3)),
        Tr_velo_cam=_homog(values["Tr_velo_cam"].reshape(3, 4)),
        Tr_imu_velo=_homog(imu.reshape(3, 4)) if imu is not None else None,
    )
    for name, m in (("R_rect", calib.R_rect), ("Tr_velo_cam", calib.Tr_velo_cam),
                    ("Tr_imu_velo", calib.Tr_imu_velo)):
        if m is not None and not _is_rotation(m[:3, :3]):
            raise UserError(f"{path}: the 3x3 part of {name} is not a rotation "
                            "(singular or scaled calib)")
        if m is not None and np.abs(m[:3, 3]).max() > MAX_COORD:
            raise UserError(f"{path}: {name} translates by more than {MAX_COORD:.0f} m")
    return calib


def _is_rotation(r: np.ndarray, tol: float = 1e-2) -> bool:
    """Orthonormal with determinant +1, to ``tol`` (real calibs are good to ~1e-6)."""
    return bool(np.abs(r @ r.T - np.eye(3)).max() < tol and abs(np.linalg.det(r) - 1.0) < tol)


def write_calib(path: Path, calib: Calib) -> None:
    """Write a calib file in the devkit key style (as the original tracking calibs)."""
    from kittishape.formats.atomic import atomic_write_text

    def fmt(m: np.ndarray) -> str:
        return " ".join(f"{v:.12e}" for v in m.ravel())

    p = calib.P2
    lines = [f"P{i}: {fmt(p)}" for i in range(4)]
    lines.append(f"R_rect {fmt(calib.R_rect[:3, :3])}")
    lines.append(f"Tr_velo_cam {fmt(calib.Tr_velo_cam[:3, :4])}")
    imu = calib.Tr_imu_velo if calib.Tr_imu_velo is not None else np.eye(4)
    lines.append(f"Tr_imu_velo {fmt(imu[:3, :4])}")
    atomic_write_text(Path(path), "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------------------- tracks
@dataclass(frozen=True)
class TrackRow:
    """One box of one track in one frame (KITTI camera conventions, metres / radians)."""

    frame: int
    track_id: int
    type: str
    h: float
    w: float
    l: float
    x: float  # bottom centre, rectified camera coordinates
    y: float
    z: float
    ry: float
    score: float = math.inf  # ground truth has no score: it passes every threshold
    alpha: float = -10.0
    bbox: tuple[float, float, float, float] = (-1.0, -1.0, -1.0, -1.0)


def _parse_rows(path: Path, ncols: int, layout: str) -> list[TrackRow]:
    rows: list[TrackRow] = []
    for lineno, line in enumerate(read_text(path, f"{layout} track file").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != ncols:
            raise UserError(
                f"{path}:{lineno}: {len(parts)} columns, expected {ncols} ({layout} format)"
            )
        rows.append(_row_from_parts(path, lineno, parts, layout))
    return rows


def _row_from_parts(path: Path, lineno: int, parts: list[str], layout: str) -> TrackRow:
    try:
        if layout == "trk_withid":  # type -1 -1 alpha x1 y1 x2 y2 h w l x y z ry score id
            frame, tid, typ, rest = 0, _int(parts[16]), parts[0], parts[3:15]
        else:  # frame id type trunc occ alpha x1 y1 x2 y2 h w l x y z ry [score]
            frame, tid, typ, rest = _int(parts[0]), _int(parts[1]), parts[2], parts[5:17]
        v = [_float(s) for s in rest]
        score = _float(parts[17]) if layout == "data_0" else (
            _float(parts[15]) if layout == "trk_withid" else math.inf
        )
    except ValueError:
        raise UserError(f"{path}:{lineno}: non-numeric value in a {layout} row "
                        "(or a frame / track id that is not an integer)") from None
    alpha, x1, y1, x2, y2, h, w, l, x, y, z, ry = v
    where = f"{path}:{lineno}"
    if not 0 <= frame < 10**9:
        raise UserError(f"{where}: frame {frame} out of range")
    if not -1 <= tid < 10**9:
        raise UserError(f"{where}: track id {tid} out of range (-1 for DontCare, else >= 0)")
    if typ != "DontCare":
        if not all(math.isfinite(a) for a in (h, w, l, x, y, z, ry)):
            raise UserError(f"{where}: NaN or infinite box values")
        if not all(0 < d <= MAX_DIM for d in (h, w, l)):
            raise UserError(f"{where}: box dimensions h w l = {h:g} {w:g} {l:g} must be "
                            f"positive and at most {MAX_DIM:g} m")
        if max(abs(x), abs(y), abs(z)) > MAX_COORD or abs(ry) > 1e3:
            raise UserError(f"{where}: box location or rotation out of range")
    if math.isnan(score) or (layout != "label_02" and not math.isfinite(score)):
        raise UserError(f"{where}: score is not a finite number")
    return TrackRow(frame, tid, typ, h, w, l, x, y, z, ry, score, alpha, (x1, y1, x2, y2))


def read_label_02(path: Path) -> list[TrackRow]:
    """Read ground-truth tracking labels ``label_02/SSSS.txt`` (17 columns, no score)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"label file not found: {path}")
    return _parse_rows(path, 17, "label_02")


def read_ab3dmot(path: Path, seq: int | None = None) -> list[TrackRow]:
    """Read AB3DMOT results: a ``data_0/SSSS.txt`` file or a ``trk_withid_0/SSSS/`` folder.

    Args:
        path: the file, a ``data_0``-style folder holding ``SSSS.txt``, or a folder of per-frame
            files (``FFFFFF.txt``) or a ``trk_withid_0``-style folder holding ``SSSS/``.
        seq: sequence number, needed when ``path`` is a folder of sequences.
    """
    path = Path(path)
    if path.is_dir() and seq is not None:
        if (path / f"{seq:04d}.txt").is_file():
            path = path / f"{seq:04d}.txt"
        elif (path / f"{seq:04d}").is_dir():
            path = path / f"{seq:04d}"
        else:
            # sequence files (SSSS.txt, four digits) but not this one's: not a folder of
            # per-frame files (FFFFFF.txt)
            others = sorted(f.name for f in path.glob("[0-9][0-9][0-9][0-9].txt"))
            if others:
                raise UserError(f"{path}: no track file {seq:04d}.txt for sequence {seq:04d} "
                                f"(the folder holds the files of {len(others)} other "
                                "sequence(s))")
    if path.is_file():
        return _parse_rows(path, 18, "data_0")
    if path.is_dir():
        files = sorted((n, f) for f in path.glob("[0-9]*.txt")
                       if (n := frame_number(f)) is not None)
        if not files:
            raise UserError(f"{path}: no sequence file or per-frame track files found")
        rows: list[TrackRow] = []
        for n, f in files:
            for r in _parse_rows(f, 17, "trk_withid"):
                rows.append(replace(r, frame=n))
        return rows
    raise UserError(f"track file or folder not found: {path}")


def read_tracks(path: Path, seq: int) -> list[TrackRow]:
    """Read tracks from a label_02 file (17 cols) or AB3DMOT output (18 cols / folders)."""
    path = Path(path)
    if path.is_dir():
        return read_ab3dmot(path, seq)
    if not path.is_file():
        raise UserError(f"track file or folder not found: {path}")
    text = read_text(path, "track file")
    first = next((ln.split() for ln in text.splitlines() if ln.strip()), None)
    if first is None:
        return []
    if len(first) == 17:
        return read_label_02(path)
    if len(first) == 18:
        return read_ab3dmot(path)
    raise UserError(
        f"{path}: unknown track format ({len(first)} columns; expected 17 for KITTI labels or "
        "18 for AB3DMOT results)"
    )


def read_object_label(path: Path) -> list[TrackRow]:
    """Read an object-benchmark ``label_2/FFFFFF.txt`` (15 columns, optional score)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"label file not found: {path}")
    rows = []
    for lineno, line in enumerate(read_text(path, "label file").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (15, 16):
            raise UserError(f"{path}:{lineno}: {len(parts)} columns, expected 15 or 16")
        rows.append(_row_from_parts(path, lineno, ["0", "-1", *parts, "0"][:18], "data_0"))
    return rows


def format_track_line(r: TrackRow, with_score: bool) -> str:
    """One row in label_02 (17 columns) or AB3DMOT data_0 (18 columns) layout."""
    x1, y1, x2, y2 = r.bbox
    s = (
        f"{r.frame} {r.track_id} {r.type} 0 0 {r.alpha:.6f} {x1:.4f} {y1:.4f} {x2:.4f} {y2:.4f} "
        f"{r.h:.6f} {r.w:.6f} {r.l:.6f} {r.x:.6f} {r.y:.6f} {r.z:.6f} {r.ry:.6f}"
    )
    return s + (f" {r.score:.4f}" if with_score else "")


# ------------------------------------------------------------------------------------------- oxts
def read_oxts_poses(path: Path) -> np.ndarray:
    """Read ``oxts/SSSS.txt`` and return IMU poses in the first frame's local ENU frame.

    Returns:
        (F, 4, 4) float64, pose of the IMU at each frame (Mercator projection as in the devkit).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"oxts file not found: {path}")
    rows = [ln.split() for ln in read_text(path, "oxts file").splitlines() if ln.strip()]
    if not rows or any(len(r) != 30 for r in rows):
        raise UserError(f"{path}: oxts rows must have 30 columns")
    try:
        data = np.array([[_float(v) for v in r] for r in rows], dtype=np.float64)
    except ValueError:
        raise UserError(f"{path}: non-numeric oxts values") from None
    lat, lon, alt, rpy = data[:, 0], data[:, 1], data[:, 2], data[:, 3:6]
    if not np.isfinite(data[:, :6]).all():
        raise UserError(f"{path}: NaN or infinite oxts pose values")
    if (np.abs(lat) >= 89.0).any() or (np.abs(lon) > 180.0).any():
        raise UserError(f"{path}: latitude / longitude out of range")
    if (np.abs(alt) > 1e5).any() or (np.abs(rpy) > 100.0).any():
        raise UserError(f"{path}: altitude or roll / pitch / yaw out of range")
    er = 6378137.0
    scale = math.cos(data[0, 0] * math.pi / 180.0)
    poses = np.zeros((len(data), 4, 4))
    for i, (lat, lon, alt, roll, pitch, yaw) in enumerate(data[:, :6]):
        tx = scale * lon * math.pi * er / 180.0
        ty = scale * er * math.log(math.tan((90.0 + lat) * math.pi / 360.0))
        cx, sx, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        cz, sz = math.cos(yaw), math.sin(yaw)
        rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        poses[i, :3, :3] = rz @ ry @ rx
        poses[i, :3, 3] = (tx, ty, alt)
        poses[i, 3, 3] = 1.0
    return np.linalg.inv(poses[0]) @ poses
