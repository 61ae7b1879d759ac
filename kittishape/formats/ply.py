"""PLY point clouds (binary little-endian float32 x y z), written atomically, and ASCII PCD reading.

Written by hand rather than through open3d so that writes are atomic, fast and import-light;
the files open in open3d, MeshLab and CloudCompare.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.atomic import atomic_write_bytes


def write_ply(path: Path, points: np.ndarray, comments: tuple[str, ...] = ()) -> None:
    """Write (N, 3) points as a binary PLY."""
    pts = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {c}" for c in comments]
    head += [f"element vertex {len(pts)}", "property float x", "property float y",
             "property float z", "end_header"]
    atomic_write_bytes(Path(path), ("\n".join(head) + "\n").encode() + pts.tobytes())


def read_ply(path: Path) -> np.ndarray:
    """Read the vertices of a PLY written by :func:`write_ply` (or any float xyz PLY).

    Returns:
        (N, 3) float32.
    """
    path = Path(path)
    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise UserError(f"{path}: not a PLY file")
    header = raw[:end].decode("ascii", "replace").splitlines()
    n, props, fmt = 0, [], ""
    in_vertex = False
    for line in header:
        p = line.split()
        if not p:
            continue
        if p[0] == "format":
            fmt = p[1]
        elif p[0] == "element":
            in_vertex = p[1] == "vertex"
            if in_vertex:
                n = int(p[2])
        elif p[0] == "property" and in_vertex:
            props.append((p[-1], p[1]))
    body = raw[end + len(b"end_header\n"):]
    names = [q[0] for q in props]
    if fmt == "ascii":
        arr = np.array(body.decode().split()[: n * len(props)], dtype=np.float64)
        arr = arr.reshape(n, len(props))
        return arr[:, [names.index(c) for c in "xyz"]].astype(np.float32)
    kinds = {"float": "<f4", "float32": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1",
             "int": "<i4", "int32": "<i4", "short": "<i2", "ushort": "<u2"}
    dtype = np.dtype([(name, kinds[t]) for name, t in props])
    rec = np.frombuffer(body, dtype=dtype, count=n)
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)


def read_pcd(path: Path) -> np.ndarray:
    """Read the xyz of an ASCII or binary PCD file (PCN's format).

    Returns:
        (N, 3) float32.
    """
    path = Path(path)
    raw = path.read_bytes()
    fields: list[str] = []
    sizes: list[int] = []
    types: list[str] = []
    n = 0
    pos = 0
    data_kind = ""
    while pos < len(raw):
        nl = raw.index(b"\n", pos)
        line = raw[pos:nl].decode("ascii", "replace").split()
        pos = nl + 1
        if not line or line[0].startswith("#"):
            continue
        key = line[0].upper()
        if key == "FIELDS":
            fields = line[1:]
        elif key == "SIZE":
            sizes = [int(s) for s in line[1:]]
        elif key == "TYPE":
            types = line[1:]
        elif key == "POINTS":
            n = int(line[1])
        elif key == "DATA":
            data_kind = line[1].lower()
            break
    if not fields or "x" not in fields:
        raise UserError(f"{path}: not a PCD file with x y z fields")
    if data_kind == "ascii":
        arr = np.array(raw[pos:].decode().split(), dtype=np.float64).reshape(-1, len(fields))
        return arr[:n, [fields.index(c) for c in "xyz"]].astype(np.float32)
    if data_kind == "binary":
        code = {"F": "f", "I": "i", "U": "u"}
        dtype = np.dtype([(f, f"<{code[t]}{s}") for f, t, s in zip(fields, types, sizes)])
        rec = np.frombuffer(raw[pos:], dtype=dtype, count=n)
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    raise UserError(f"{path}: PCD DATA '{data_kind}' not supported (ascii or binary)")


def write_pcd(path: Path, points: np.ndarray) -> None:
    """Write (N, 3) points as an ASCII PCD (PCN's layout)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
            f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {len(pts)}\nDATA ascii\n")
    body = "\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts)
    atomic_write_bytes(Path(path), (head + body + "\n").encode())
