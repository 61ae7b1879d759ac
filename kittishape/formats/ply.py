"""PLY point clouds (binary little-endian float32 x y z), written atomically, and ASCII PCD reading.

Written by hand rather than through open3d so that writes are atomic, fast and import-light;
the files open in open3d, MeshLab and CloudCompare.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.atomic import atomic_write_bytes
from kittishape.formats.files import NotReadableError, read_regular


def write_ply(path: Path, points: np.ndarray, comments: tuple[str, ...] = ()) -> None:
    """Write (N, 3) points as a binary PLY."""
    pts = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {c}" for c in comments]
    head += [f"element vertex {len(pts)}", "property float x", "property float y",
             "property float z", "end_header"]
    atomic_write_bytes(Path(path), ("\n".join(head) + "\n").encode() + pts.tobytes())


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
MAX_POINTS = 10**9  # a header claiming more is corrupt


def _bytes(path: Path, what: str) -> bytes:
    try:
        return read_regular(Path(path))
    except OSError as e:
        raise UserError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    except NotReadableError as e:
        raise UserError(f"{path}: cannot read the {what} ({e.reason})") from None


def _count(path: Path, word: str, what: str) -> int:
    try:
        n = int(word)
    except ValueError:
        raise UserError(f"{path}: {what} count '{word}' is not an integer") from None
    if not 0 <= n <= MAX_POINTS:
        raise UserError(f"{path}: {what} count {n} out of range")
    return n


def _ascii_values(path: Path, body: bytes, n: int, width: int, kind: str) -> np.ndarray:
    """The first ``n`` rows of ``width`` numbers of an ASCII body, as float64."""
    try:
        tokens = body.decode("ascii").split()
    except UnicodeDecodeError:
        raise UserError(f"{path}: non-ASCII bytes in an ASCII {kind} body") from None
    if len(tokens) < n * width:
        raise UserError(f"{path}: truncated {kind} ({len(tokens) // max(width, 1)} of {n} "
                        "points)")
    try:
        return np.array(tokens[: n * width], dtype=np.float64).reshape(n, width)
    except ValueError:
        raise UserError(f"{path}: non-numeric value in the {kind} body") from None


def _binary_xyz(path: Path, body: bytes, dtype: np.dtype, n: int, kind: str) -> np.ndarray:
    if len(body) < n * dtype.itemsize:
        raise UserError(f"{path}: truncated {kind} ({len(body) // max(dtype.itemsize, 1)} of {n} "
                        "points)")
    rec = np.frombuffer(body, dtype=dtype, count=n)
    return np.stack([rec["x"].reshape(n), rec["y"].reshape(n), rec["z"].reshape(n)],
                    axis=1).astype(np.float32)


def read_ply(path: Path) -> np.ndarray:
    """Read the vertices of a PLY written by :func:`write_ply` (or any PLY whose vertex
    element comes first and has scalar x, y, z properties; ascii or binary).

    Returns:
        (N, 3) float32 (N may be 0; values are returned as stored, NaN included).

    Raises:
        UserError: unreadable, not a PLY, a malformed header, or a truncated body.
    """
    path = Path(path)
    raw = _bytes(path, "PLY file")
    m = re.search(rb"(?m)^end_header\r?\n", raw)
    if not (raw.startswith(b"ply\n") or raw.startswith(b"ply\r\n")) or m is None:
        raise UserError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    try:
        header = raw[: m.start()].decode("ascii").splitlines()[1:]
    except UnicodeDecodeError:
        raise UserError(f"{path}: non-ASCII bytes in the PLY header") from None
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in header:
        p = line.split()
        if not p or p[0] in ("comment", "obj_info"):
            continue
        if p[0] == "format" and len(p) == 3 and p[1] in _PLY_FORMATS and fmt is None:
            fmt = p[1]
        elif p[0] == "element" and len(p) == 3:
            elements.append((p[1], _count(path, p[2], f"element {p[1]}"), []))
        elif p[0] == "property" and elements and len(p) == 3 and p[1] in _PLY_TYPES:
            elements[-1][2].append((p[2], p[1]))
        elif p[0] == "property" and elements and len(p) == 5 and p[1] == "list":
            elements[-1][2].append((p[4], "list"))
        else:
            raise UserError(f"{path}: malformed PLY header line '{line[:60]}'")
    if fmt is None:
        raise UserError(f"{path}: PLY header has no valid format line")
    if not elements or elements[0][0] != "vertex":
        raise UserError(f"{path}: the first PLY element must be 'vertex'")
    _, n, props = elements[0]
    names = [q[0] for q in props]
    if any(names.count(c) != 1 for c in "xyz") or len(set(names)) != len(names):
        raise UserError(f"{path}: PLY vertex needs exactly one x, y and z property")
    if any(t == "list" for _, t in props):
        raise UserError(f"{path}: list properties in the PLY vertex element are not supported")
    body = raw[m.end():]
    if fmt == "ascii":
        arr = _ascii_values(path, body, n, len(props), "PLY")
        return arr[:, [names.index(c) for c in "xyz"]].astype(np.float32)
    order = _PLY_FORMATS[fmt]
    dtype = np.dtype([(name, order + _PLY_TYPES[t]) for name, t in props])
    return _binary_xyz(path, body, dtype, n, "PLY")


def read_pcd(path: Path) -> np.ndarray:
    """Read the xyz of an ASCII or binary PCD file (PCN's format).

    Returns:
        (N, 3) float32.

    Raises:
        UserError: unreadable, a malformed header, an unsupported layout, or a truncated body.
    """
    path = Path(path)
    raw = _bytes(path, "PCD file")
    head: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in head:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise UserError(f"{path}: not a PCD file (no DATA line in the header)")
        try:
            line = raw[pos:nl].decode("ascii").split()
        except UnicodeDecodeError:
            raise UserError(f"{path}: non-ASCII bytes in the PCD header") from None
        pos = nl + 1
        if line and not line[0].startswith("#"):
            head[line[0].upper()] = line[1:]
    fields = head.get("FIELDS", [])
    if not fields or any(fields.count(c) != 1 for c in "xyz") \
            or len(set(fields)) != len(fields):
        raise UserError(f"{path}: not a PCD file with x y z fields")
    k = len(fields)
    sizes, types = head.get("SIZE", ["4"] * k), head.get("TYPE", ["F"] * k)
    counts = head.get("COUNT", ["1"] * k)
    if not len(sizes) == len(types) == len(counts) == k:
        raise UserError(f"{path}: PCD FIELDS, SIZE, TYPE and COUNT differ in length")
    valid = {"F": ("4", "8"), "I": ("1", "2", "4", "8"), "U": ("1", "2", "4", "8")}
    if any(t not in valid or s not in valid[t] for t, s in zip(types, sizes)):
        raise UserError(f"{path}: unsupported PCD SIZE / TYPE")
    if not all(c.isdigit() and 1 <= int(c) <= 1024 for c in counts):
        raise UserError(f"{path}: PCD COUNT values must be integers 1..1024")
    cnt = [int(c) for c in counts]
    if any(cnt[fields.index(c)] != 1 for c in "xyz"):
        raise UserError(f"{path}: PCD x, y, z must have COUNT 1")
    if "POINTS" in head:
        n = _count(path, _one(head["POINTS"]), "POINTS")
    else:
        n = (_count(path, _one(head.get("WIDTH", ["?"])), "WIDTH")
             * _count(path, _one(head.get("HEIGHT", ["1"])), "HEIGHT"))
    kind = head["DATA"][0].lower() if len(head["DATA"]) == 1 else "?"
    if kind == "ascii":
        cols = np.cumsum([0, *cnt])
        arr = _ascii_values(path, raw[pos:], n, int(cols[-1]), "PCD")
        return arr[:, [int(cols[fields.index(c)]) for c in "xyz"]].astype(np.float32)
    if kind == "binary":
        code = {"F": "f", "I": "i", "U": "u"}
        dtype = np.dtype([(f, f"<{code[t]}{s}", (c,)) if c > 1 else (f, f"<{code[t]}{s}")
                          for f, t, s, c in zip(fields, types, sizes, cnt)])
        return _binary_xyz(path, raw[pos:], dtype, n, "PCD")
    raise UserError(f"{path}: PCD DATA '{' '.join(head['DATA'])[:20]}' not supported "
                    "(ascii or binary)")


def _one(values: list[str]) -> str:
    """A header keyword's single value; '?' (not an integer) when it has none or several."""
    return values[0] if len(values) == 1 else "?"


def write_pcd(path: Path, points: np.ndarray) -> None:
    """Write (N, 3) points as an ASCII PCD (PCN's layout)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
            f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {len(pts)}\nDATA ascii\n")
    body = "\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts)
    atomic_write_bytes(Path(path), (head + body + "\n").encode())
